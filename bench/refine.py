"""Table 2 ablation: raw, Kalman, mean, median, One Euro, Pose Refiner stage 1 and 1+2 on held-out scans.

Protocol (paper Table 2, on simulated data): 5 free-scanning trials of 60 s at 30 Hz whose seeds are not used
in training (training draws all its scans from one generator seeded with the training seed, 0 by default;
these trials use seeds 1000..1004), clean trajectories from the simulator's trajectory model
(:func:`mlrecon.refine.trajectories.make_sim_trajectory`, mode ``free``), noisy input from the tracker error
model of :mod:`mlrecon.refine.noise` fitted to our tracker's residuals (``error_model=hand``: the hand-set
model), not real tracker output. Every method gets the
same noisy sequence with its missing frames; metrics from :func:`mlrecon.eval.poses.pose_metrics` (missing
frames are not scored), reported as [mean, std] over the trials. Timing: offline refiner inference on a
10,000-frame sequence against the median filter on the same sequence, best of 3 each.

Options (``-o KEY=VALUE``): ``trials`` (5), ``seconds`` (60), ``model`` (ONNX path), ``timing_frames``
(10000), ``seed0`` (1000), ``source`` (``sim`` or ``own``: the refiner's own trajectory model),
``error_model`` (``fitted`` or ``hand``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.errors import OptionError
from mlrecon.eval.poses import PoseSeries, pose_metrics
from mlrecon.refine.baselines import kalman_filter, mean_filter, median_filter, one_euro_filter
from mlrecon.refine.dataset import Scan, make_scan
from mlrecon.refine.inference import DEFAULT_MODEL, OnlineRefiner, OnnxRefiner, refine_sequence
from mlrecon.refine.noise import TrackerErrorModel, fitted_error_model

KEYS = ("APE_mm", "ARE_deg", "MD_mm", "MRE_deg")


def _series(t: np.ndarray, T: np.ndarray, valid: np.ndarray) -> PoseSeries:
    return PoseSeries(np.round(t * 1e9).astype(np.int64), T, valid)


def _online(refiner: OnnxRefiner, t: np.ndarray, T: np.ndarray, valid: np.ndarray) -> np.ndarray:
    online = OnlineRefiner(refiner, window=256, latency=30)
    out = T.copy()
    items: list[tuple[object, np.ndarray | None]] = []
    for i in range(len(t)):
        items += online.push(i, float(t[i]), T[i] if valid[i] else None)
    items += online.flush()
    for key, Ti in items:
        if Ti is not None:
            out[int(key)] = Ti  # type: ignore[call-overload]
    return out


def _methods(refiner: OnnxRefiner) -> dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]]:
    return {
        "raw": lambda t, T, v: T,
        "kalman": lambda t, T, v: kalman_filter(t, T, v),
        "mean": lambda t, T, v: mean_filter(T, v, 15),
        "median": lambda t, T, v: median_filter(T, v, 15),
        "one_euro": lambda t, T, v: one_euro_filter(t, T, v),
        "refiner_s1": lambda t, T, v: refine_sequence(refiner, t, T, v, output="stage1"),
        "refiner_s1s2": lambda t, T, v: refine_sequence(refiner, t, T, v, output="stage2"),
        "refiner_s1s2_online": lambda t, T, v: _online(refiner, t, T, v),
    }


def _best_of(fn: Callable[[], object], n: int = 3) -> float:
    best = float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick", False))
    trials = int(options.get("trials", 2 if quick else 5))
    seconds = float(options.get("seconds", 20 if quick else 60))
    n_time = int(options.get("timing_frames", 2000 if quick else 10000))
    seed0 = int(options.get("seed0", 1000))
    model = Path(str(options.get("model", DEFAULT_MODEL)))
    source = str(options.get("source", "sim"))
    which = str(options.get("error_model", "fitted"))
    if which not in ("fitted", "hand"):
        raise OptionError(f"option error_model={which}: expected fitted or hand")
    err = fitted_error_model() if which == "fitted" else TrackerErrorModel()
    refiner = OnnxRefiner(model)
    methods = _methods(refiner)
    per: dict[str, list[dict[str, Any]]] = {k: [] for k in methods}
    scans: list[Scan] = []
    for k in range(trials):
        scan = make_scan(
            np.random.default_rng(seed0 + k), mode="free", seconds=seconds, model=err, source=source
        )
        scans.append(scan)
        truth = _series(scan.t, scan.clean, np.ones(len(scan.t), bool))
        for name, fn in methods.items():
            est = fn(scan.t, scan.noisy, scan.valid)
            per[name].append(pose_metrics(_series(scan.t, est, scan.valid), truth))
    rows = {
        name: {
            k: [float(np.mean([r[k] for r in runs])), float(np.std([r[k] for r in runs], ddof=1))]
            for k in KEYS
        }
        for name, runs in per.items()
    }
    # Timing on one long sequence (concatenated free scans).
    rng = np.random.default_rng(seed0 + 100)
    long = make_scan(rng, mode="free", seconds=n_time / 30.0 + 1, model=err, source=source)
    t, T, v = long.t[:n_time], long.noisy[:n_time], long.valid[:n_time]
    refine_sequence(refiner, t, T, v)  # warm-up
    t_ref = _best_of(lambda: refine_sequence(refiner, t, T, v))
    t_med = _best_of(lambda: median_filter(T, v, 15))
    md = {k: rows[k]["MD_mm"][0] for k in rows if k != "refiner_s1s2_online"}
    mre = {k: rows[k]["MRE_deg"][0] for k in rows if k != "refiner_s1s2_online"}
    goals = {
        "lowest_MD": min(md, key=md.__getitem__) == "refiner_s1s2",
        "lowest_MRE": min(mre, key=mre.__getitem__) == "refiner_s1s2",
        "APE_not_worse_than_raw": rows["refiner_s1s2"]["APE_mm"][0] <= rows["raw"]["APE_mm"][0],
        "MD_at_most_fifth_of_raw": rows["refiner_s1s2"]["MD_mm"][0] <= rows["raw"]["MD_mm"][0] / 5,
        "inference_under_0_5_s": t_ref < 0.5,
    }
    return {
        "rows": rows,
        "protocol": {
            "trials": trials,
            "seconds": seconds,
            "rate_hz": 30.0,
            "mode": "free",
            "trajectories": source,
            "seeds": [seed0 + k for k in range(trials)],
            "input": f"tracker error model ({which}: mlrecon.refine.noise), not real tracker output",
            "error_model": err.to_dict(),
            "windows": {"mean": 15, "median": 15},
            "online": {"window": 256, "latency_frames": 30},
            "model": str(model),
            "missing_pct": float(np.mean([100 * (~s.valid).mean() for s in scans])),
        },
        "timing": {
            "frames": n_time,
            "refiner_s": t_ref,
            "median_s": t_med,
            "refiner_over_median": t_ref / t_med,
        },
        "goals": goals,
    }
