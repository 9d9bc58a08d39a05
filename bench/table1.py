"""Table 1: the full chain (segmentation, tracking, divergence recovery, refinement) on simulated scans.

For each mode (linear, back-and-forth, spiral) and seed (0..4): ``mlrecon simulate`` a freehand scan of
phantom A at the simulator's nominal duration for the mode; run the tracking part of the default
``pipeline.yaml`` on it (``segment.reference``, ``track.icg`` <-> ``detect.divergence`` / ``reinit.global``)
with ``refine.pose_refiner`` for refinement and no compounding (option ``graph`` runs another file); score
``/probe/pose/refined`` and ``/probe/pose/tracked`` against ``/truth/probe_pose`` with
:func:`mlrecon.eval.poses.pose_metrics`. Rows per mode and estimate with the paper's Table 1 columns as
[mean, std] over the seeds, and the paper's goals for the refined rows.

Resumable: with ``workdir`` the simulated recordings (``MODE_SEED.mcap``, the simulator's bytes are a function
of its arguments) are kept there and reused by later runs, so a rerun after a tracker change only reruns the
chain; ``chain=reuse`` also reuses the chain outputs (``MODE_SEED_out.mcap``) where they exist, to score
other refiner settings on the same tracked poses. Files are written under a temporary name and renamed
when complete, so an interrupted run leaves nothing half-written to reuse.

Refiner variants: besides ``MODE/refined`` (the chain's own ``refine`` stage) and ``MODE/tracked``, rows
``MODE/VARIANT`` refine the chain's ``/probe/pose/tracked`` in-process with other settings (option
``variants``, comma-separated, default all of :data:`VARIANTS`): the network's stage-1 output, other
``max_gap`` values, the online mode, and the median and Kalman baselines.

Options (``-o KEY=VALUE``): ``seeds`` (5), ``seconds`` (override every mode's duration), ``graph`` (a
pipeline file), ``resolution`` (``640x480``), ``workdir`` (keep and reuse recordings there; default a
temporary folder), ``chain`` (``rerun`` (default) or ``reuse``), ``variants``, ``modes`` (comma-separated).
"""

from __future__ import annotations

import contextlib
import io
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.cli import main as cli_main
from mlrecon.cli.bench import BENCH_DIR, load_path
from mlrecon.errors import OptionError
from mlrecon.eval.poses import PoseSeries, pose_metrics
from mlrecon.io.mcap_io import read
from mlrecon.refine.baselines import kalman_filter, median_filter
from mlrecon.refine.inference import OnlineRefiner, OnnxRefiner, refine_sequence

MODES = {"linear": 12.5, "back-and-forth": 22.4, "spiral": 24.0}
KEYS = ("FDR_pct", "ADR_pct", "APE_mm", "ARE_deg", "MD_mm", "MRE_deg", "TD_mm", "missing_pct")
GOALS = {
    "linear": {"FDR_pct": 0.36},
    "back-and-forth": {"APE_mm": 0.88, "ARE_deg": 0.48},
    "spiral": {"APE_mm": 1.44},
}
_pipeline = load_path(BENCH_DIR / "_pipeline.py")
# the tracking part of the default pipeline.yaml with its refiner, no compounding
CHAIN = _pipeline.pipeline_subset(
    (*_pipeline.TRACKING_STAGES, "refine"),
    record=["/probe/pose/tracked", "/probe/pose/refined", "/probe/divergence", "/truth/probe_pose"],
)


def _cli(args: list[str]) -> None:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli_main(args)
    if rc != 0:
        raise RuntimeError(f"mlrecon {' '.join(args)} failed ({rc}): {err.getvalue().strip()[-500:]}")


def _series(path: Path, channel: str) -> PoseSeries:
    return PoseSeries.from_samples((t, p.T, p.valid) for _, t, p in read(path, [channel]))


def _online(refiner: OnnxRefiner, t: np.ndarray, T: np.ndarray, v: np.ndarray) -> np.ndarray:
    online = OnlineRefiner(refiner, window=256, latency=30)
    out = T.copy()
    items: list[tuple[object, np.ndarray | None]] = []
    for i in range(len(t)):
        items += online.push(i, float(t[i]), T[i] if v[i] else None)
    for key, Ti in items + online.flush():
        if Ti is not None:
            out[int(key)] = Ti  # type: ignore[call-overload]
    return out


Variant = Callable[[OnnxRefiner, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
VARIANTS: dict[str, Variant] = {
    "offline": lambda r, t, T, v: refine_sequence(r, t, T, v),
    "stage1": lambda r, t, T, v: refine_sequence(r, t, T, v, output="stage1"),
    "max_gap_10": lambda r, t, T, v: refine_sequence(r, t, T, v, max_gap=10),
    "max_gap_90": lambda r, t, T, v: refine_sequence(r, t, T, v, max_gap=90),
    "pad_32": lambda r, t, T, v: refine_sequence(r, t, T, v, pad=32),
    "pad_128": lambda r, t, T, v: refine_sequence(r, t, T, v, pad=128),
    "online": _online,
    "median15": lambda r, t, T, v: median_filter(T, v, 15),
    "kalman": lambda r, t, T, v: kalman_filter(t, T, v),
}
"""Refinements of the tracked poses scored beside the chain's own (offline with the defaults, max_gap 30)."""


def _variant(refiner: OnnxRefiner, name: str, tracked: PoseSeries) -> PoseSeries:
    t = tracked.t_ns * 1e-9
    if not tracked.valid.any():
        return tracked
    return PoseSeries(tracked.t_ns, VARIANTS[name](refiner, t, tracked.T, tracked.valid), tracked.valid)


def _simulate(rec: Path, mode: str, seconds: float, seed: int, resolution: str) -> None:
    """Simulate ``rec`` unless it exists as that very scan (written under a temporary name, renamed when
    complete); a kept recording of another scan (other length, resolution, ...) is simulated again."""
    if rec.is_file():
        why = _pipeline.recording_mismatch(
            rec, mode=mode, seed=seed, seconds=seconds, resolution=resolution, phantom="A", faults=""
        )
        if not why:
            return
        print(f"table1: {why}: simulating it again", file=sys.stderr, flush=True)
    part = rec.with_name(rec.stem + ".part.mcap")
    _cli(_pipeline.simulate_args(mode, seed, seconds, resolution, part))
    part.rename(rec)


def _stats(runs: list[dict[str, Any]]) -> dict[str, list[float]]:
    out = {}
    for k in KEYS:
        v = np.array([float(r[k]) for r in runs], float)
        v = v[np.isfinite(v)]
        out[k] = [float(v.mean()) if v.size else float("nan"), float(v.std(ddof=1)) if v.size > 1 else 0.0]
    return out


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick", False))
    seeds = int(options.get("seeds", 1 if quick else 5))
    override = options.get("seconds", 3.0 if quick else None)
    resolution = str(options.get("resolution", "320x240" if quick else "640x480"))
    keep = options.get("workdir")
    reuse = str(options.get("chain", "rerun"))
    if reuse not in ("rerun", "reuse"):
        raise OptionError(f"option chain={reuse}: expected rerun or reuse")
    names = [v for v in str(options.get("variants", ",".join(VARIANTS))).split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise OptionError(
            f"option variants: unknown {', '.join(unknown)}; expected some of {', '.join(VARIANTS)}"
        )
    modes = [m for m in str(options.get("modes", ",".join(MODES))).split(",") if m]
    if any(m not in MODES for m in modes):
        raise OptionError(f"option modes={options['modes']}: expected some of {', '.join(MODES)}")
    refiner = OnnxRefiner()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(str(keep)) if keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if "graph" in options:
            graph = Path(str(options["graph"]))
        else:
            graph = work / "chain.yaml"
            graph.write_text(CHAIN)
        rows: dict[str, dict[str, list[float]]] = {}
        per_run: list[dict[str, Any]] = []
        t_chain = 0.0
        for mode in modes:
            seconds = float(override) if override is not None else MODES[mode]
            runs: dict[str, list[dict[str, Any]]] = {"refined": [], "tracked": [], **{v: [] for v in names}}
            for seed in range(seeds):
                print(f"table1: {mode} seed {seed} ({seconds:.1f} s)", file=sys.stderr, flush=True)
                tag = f"{mode}_{seed}" if override is None else f"{mode}_{seed}_{seconds:g}s"
                rec = work / f"{tag}.mcap"
                out = work / f"{tag}_out.mcap"
                _simulate(rec, mode, seconds, seed, resolution)
                if reuse == "rerun" or not out.is_file():
                    part = out.with_name(out.stem + ".part.mcap")
                    t0 = time.perf_counter()
                    _cli(["run", str(graph), "--input", str(rec), "--output", str(part)])
                    t_chain += time.perf_counter() - t0
                    part.rename(out)
                truth = _series(out, "/truth/probe_pose")
                tracked = _series(out, "/probe/pose/tracked")
                ests = {"refined": _series(out, "/probe/pose/refined"), "tracked": tracked}
                ests.update({v: _variant(refiner, v, tracked) for v in names})
                for est, series in ests.items():
                    m = pose_metrics(series, truth)
                    runs[est].append(m)
                    per_run.append({"mode": mode, "seed": seed, "estimate": est, **m})
            for est, rs in runs.items():
                rows[f"{mode}/{est}"] = _stats(rs)
    goals = {
        mode: {k: rows[f"{mode}/refined"][k][0] <= v for k, v in g.items()}
        for mode, g in GOALS.items()
        if mode in modes
    }
    return {
        "rows": rows,
        "goals": goals,
        "protocol": {
            "seeds": seeds,
            "seconds": override or MODES,
            "resolution": resolution,
            "graph": str(graph),
            "chain": reuse,
            "variants": names,
            "chain_wall_s": t_chain,
        },
        "runs": per_run,
    }
