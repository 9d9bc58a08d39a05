"""Table 1: the full chain (segmentation, tracking, divergence recovery, refinement) on simulated scans.

For each mode (linear, back-and-forth, spiral) and seed (0..4): ``mlrecon simulate`` a freehand scan of
phantom A at the simulator's nominal duration for the mode; run the tracking part of the default
``pipeline.yaml`` on it (``segment.reference``, ``track.icg`` <-> ``detect.divergence`` / ``reinit.global``)
with ``refine.pose_refiner`` for refinement and no compounding (option ``graph`` runs another file); score
``/probe/pose/refined`` and ``/probe/pose/tracked`` against ``/truth/probe_pose`` with
:func:`mlrecon.eval.poses.pose_metrics`. Rows per mode and estimate with the paper's Table 1 columns as
[mean, std] over the seeds, and the paper's goals for the refined rows.

Options (``-o KEY=VALUE``): ``seeds`` (5), ``seconds`` (override every mode's duration), ``graph`` (a
pipeline file), ``resolution`` (``640x480``), ``workdir`` (keep recordings there; default a temporary folder).
"""

from __future__ import annotations

import contextlib
import io
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.cli import main as cli_main
from mlrecon.cli.bench import BENCH_DIR, load_path
from mlrecon.eval.poses import PoseSeries, pose_metrics
from mlrecon.io.mcap_io import read

MODES = {"linear": 12.5, "back-and-forth": 22.4, "spiral": 24.0}
KEYS = ("FDR_pct", "ADR_pct", "APE_mm", "ARE_deg", "MD_mm", "MRE_deg", "TD_mm")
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
        for mode, nominal in MODES.items():
            seconds = float(override) if override is not None else nominal
            runs: dict[str, list[dict[str, Any]]] = {"refined": [], "tracked": []}
            for seed in range(seeds):
                print(f"table1: {mode} seed {seed} ({seconds:.1f} s)", file=sys.stderr, flush=True)
                rec = work / f"{mode}_{seed}.mcap"
                out = work / f"{mode}_{seed}_out.mcap"
                _cli(
                    [
                        "simulate",
                        "--mode",
                        mode,
                        "--phantom",
                        "A",
                        "--seconds",
                        str(seconds),
                        "--seed",
                        str(seed),
                        "--resolution",
                        resolution,
                        "--out",
                        str(rec),
                    ]
                )
                _cli(["run", str(graph), "--input", str(rec), "--output", str(out)])
                truth = _series(out, "/truth/probe_pose")
                for est, channel in (("refined", "/probe/pose/refined"), ("tracked", "/probe/pose/tracked")):
                    m = pose_metrics(_series(out, channel), truth)
                    runs[est].append(m)
                    per_run.append({"mode": mode, "seed": seed, "estimate": est, **m})
            for est, rs in runs.items():
                rows[f"{mode}/{est}"] = _stats(rs)
    goals = {mode: {k: rows[f"{mode}/refined"][k][0] <= v for k, v in g.items()} for mode, g in GOALS.items()}
    return {
        "rows": rows,
        "goals": goals,
        "protocol": {
            "seeds": seeds,
            "seconds": override or MODES,
            "resolution": resolution,
            "graph": str(graph),
        },
        "runs": per_run,
    }
