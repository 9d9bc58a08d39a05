"""Pose accuracy metrics of an estimated pose stream against ground truth (paper.md, "Reported results").

Definitions (all on the probe origin, the centre of the transducer face, and the probe rotation):

Time alignment
    Each estimate sample at log time ``t`` is compared with the truth *interpolated at the same log time*
    (rotation by slerp, translation linearly, :func:`mlrecon.geometry.transforms.interpolate_pose`) between
    the two valid truth samples that bracket ``t``. Estimates outside the truth's time span, or whose bracket
    contains a missing truth sample, are not scored. Both streams are T_C_P in the camera frame stamped with
    camera time (the US lag plays no part here). Missing estimates (``Pose.valid`` false) are not scored
    but counted in ``missing_pct``.
Frame alignment
    ``align="none"`` (default): absolute errors in the camera frame (the estimate and the truth are in the
    same frame). ``align="first"``: both trajectories are first expressed relative to their own first scored
    pose (T_0^-1 T_i), the convention of sensorless freehand-US papers where only relative motion is known.
Drift / position error
    ``e_i = ||p_est,i - p_true,i||`` in metres (reported in mm).
Rotation error
    ``r_i = angle(R_est,i^T R_true,i)``, the geodesic angle (reported in degrees).
APE_mm, ARE_deg
    Means of ``e_i`` and ``r_i`` over scored samples.
MD_mm, MRE_deg
    Maxima of ``e_i`` and ``r_i`` over scored samples.
TD_mm
    Distance travelled by the true probe origin over the scored time span: the length of the polyline through
    the valid truth positions, from the first to the last scored time (ends interpolated linearly).
FDR_pct
    Final drift rate: ``e`` at the last scored sample divided by TD, times 100.
ADR_pct
    Average drift rate: mean over scored samples ``i`` of ``e_i / TD_i``, with ``TD_i`` the distance travelled
    from the first scored time to sample ``i``; samples with ``TD_i`` under ``min_travel_m`` (1 mm) are left
    out so the ratio is not dominated by a near-zero denominator. Times 100.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

from mlrecon.geometry.transforms import interpolate_pose, invert, rotation_angle


@dataclasses.dataclass
class PoseSeries:
    """A time series of poses.

    Attributes
    ----------
    t_ns : ndarray
        (N,) int64 log times, nanoseconds, non-decreasing.
    T : ndarray
        (N, 4, 4) float64 poses (ignored where not valid).
    valid : ndarray
        (N,) bool.
    """

    t_ns: np.ndarray
    T: np.ndarray
    valid: np.ndarray

    @staticmethod
    def from_samples(samples: Iterable[tuple[int, np.ndarray, bool]]) -> PoseSeries:
        """Build from (log_time_ns, T (4, 4), valid) tuples, sorted by time (stable)."""
        items = sorted(samples, key=lambda s: s[0])
        if not items:
            return PoseSeries(np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros(0, bool))
        t = np.array([s[0] for s in items], np.int64)
        T = np.stack([np.asarray(s[1], float) for s in items])
        v = np.array([bool(s[2]) for s in items])
        return PoseSeries(t, T, v)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


def interpolate_truth(truth: PoseSeries, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Truth poses at the times ``t_ns``.

    Parameters
    ----------
    truth : PoseSeries
        Ground truth, sorted by time.
    t_ns : ndarray
        (M,) query times, ns.

    Returns
    -------
    T : ndarray
        (M, 4, 4) interpolated truth (identity where not available).
    ok : ndarray
        (M,) bool: the query lies within the truth's span and both bracketing samples are valid.
    """
    t_ns = np.asarray(t_ns, np.int64)
    M = t_ns.shape[0]
    out = np.tile(np.eye(4), (M, 1, 1))
    ok = np.zeros(M, bool)
    n = len(truth)
    if n == 0 or M == 0:
        return out, ok
    hi = np.searchsorted(truth.t_ns, t_ns, side="left")
    exact = (hi < n) & (truth.t_ns[np.minimum(hi, n - 1)] == t_ns)
    # exact hits use that sample; else bracket [hi-1, hi]
    i1 = np.clip(hi, 0, n - 1)
    i0 = np.clip(hi - 1, 0, n - 1)
    inside = (hi > 0) & (hi < n)
    ex = exact & truth.valid[i1]
    out[ex] = truth.T[i1[ex]]
    ok[ex] = True
    br = ~exact & inside & truth.valid[i0] & truth.valid[i1]
    if np.any(br):
        t0 = truth.t_ns[i0[br]].astype(float)
        t1 = truth.t_ns[i1[br]].astype(float)
        s = (t_ns[br].astype(float) - t0) / np.maximum(t1 - t0, 1.0)
        out[br] = interpolate_pose(truth.T[i0[br]], truth.T[i1[br]], s)
        ok[br] = True
    return out, ok


def arc_length(truth: PoseSeries, t_ns: np.ndarray) -> np.ndarray:
    """Distance (m) travelled by the truth origin from its first valid sample to each time in ``t_ns``.

    The valid truth positions are joined by straight segments (the same linear interpolation as
    :func:`interpolate_truth`), so the arc length at a time between two samples is interpolated linearly.

    Parameters
    ----------
    truth : PoseSeries
    t_ns : ndarray
        (M,) times, ns.

    Returns
    -------
    ndarray
        (M,) metres (clamped to the ends of the truth's span).
    """
    tv = truth.t_ns[truth.valid].astype(float)
    if tv.size == 0:
        return np.zeros(len(t_ns))
    P = truth.T[truth.valid, :3, 3]
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    return np.interp(np.asarray(t_ns, float), tv, S)


def pose_metrics(
    estimate: PoseSeries,
    truth: PoseSeries,
    align: str = "none",
    min_travel_m: float = 1e-3,
) -> dict[str, float | int | str]:
    """All metrics of ``estimate`` against ``truth`` (definitions in the module docstring).

    Parameters
    ----------
    estimate, truth : PoseSeries
    align : {"none", "first"}
    min_travel_m : float
        Distance travelled below which a sample is left out of ADR, metres.

    Returns
    -------
    dict
        ``APE_mm, ARE_deg, MD_mm, MRE_deg, FDR_pct, ADR_pct, TD_mm`` (NaN when nothing could be scored),
        ``n_estimates, n_scored, missing_pct, duration_s, align``.
    """
    if align not in ("none", "first"):
        raise ValueError(f"align must be 'none' or 'first', got {align!r}")
    n_est = len(estimate)
    Tt, ok = interpolate_truth(truth, estimate.t_ns)
    scored = ok & estimate.valid
    n_missing = int(np.sum(~estimate.valid))
    res: dict[str, float | int | str] = {
        "n_estimates": n_est,
        "n_scored": int(np.sum(scored)),
        "missing_pct": 100.0 * n_missing / n_est if n_est else float("nan"),
        "align": align,
    }
    nan = float("nan")
    keys = ("APE_mm", "ARE_deg", "MD_mm", "MRE_deg", "FDR_pct", "ADR_pct", "TD_mm")
    if not np.any(scored):
        res.update({k: nan for k in keys})
        res["duration_s"] = 0.0
        return res
    te = estimate.t_ns[scored]
    Te = estimate.T[scored]
    Tt = Tt[scored]
    if align == "first":
        Te = invert(Te[0]) @ Te
        Tt = invert(Tt[0]) @ Tt
    e = np.linalg.norm(Te[:, :3, 3] - Tt[:, :3, 3], axis=1)
    r = rotation_angle(np.swapaxes(Te[:, :3, :3], 1, 2) @ Tt[:, :3, :3])
    # cumulative travelled distance at each scored sample
    S = arc_length(truth, te)
    td_i = S - S[0]
    TD = float(td_i[-1])
    use = td_i >= min_travel_m
    res.update(
        {
            "APE_mm": float(np.mean(e)) * 1e3,
            "ARE_deg": float(np.degrees(np.mean(r))),
            "MD_mm": float(np.max(e)) * 1e3,
            "MRE_deg": float(np.degrees(np.max(r))),
            "FDR_pct": 100.0 * float(e[-1]) / TD if TD >= min_travel_m else nan,
            "ADR_pct": 100.0 * float(np.mean(e[use] / td_i[use])) if np.any(use) else nan,
            "TD_mm": TD * 1e3,
            "duration_s": float(te[-1] - te[0]) * 1e-9,
        }
    )
    return res


def summarize(runs: list[dict[str, float | int | str]], keys: Iterable[str]) -> dict[str, dict[str, float]]:
    """Mean and (sample) standard deviation of metric ``keys`` over several runs, ignoring NaN."""
    out: dict[str, dict[str, float]] = {}
    for k in keys:
        v = np.array([float(r[k]) for r in runs if k in r], float)
        v = v[np.isfinite(v)]
        out[k] = {
            "mean": float(np.mean(v)) if v.size else float("nan"),
            "std": float(np.std(v, ddof=1)) if v.size > 1 else 0.0 if v.size else float("nan"),
            "n": int(v.size),
        }
    return out
