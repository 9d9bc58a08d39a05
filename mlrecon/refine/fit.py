"""Fit the tracker error model (:class:`mlrecon.refine.noise.TrackerErrorModel`) to real tracker residuals.

Input: per scan, the residual of the tracked poses against the truth at the same times, translation
``dp = p_est - p_true`` in the camera frame (m) and rotation ``dw = log(R_true^T R_est)`` in the probe frame
(rad), with the tracker's validity mask (:func:`residuals` computes them). The fit takes the parts of the
model in turn:

1. **Missing spans**: runs of invalid frames between the first and the last valid frame of a scan (the
   start-up before the first pose is the global search's, not the tracker's, and is not counted); rate per
   second of tracked time and the range of lengths.
2. **Gross errors**: frames more than ``gross_m`` or ``gross_rad`` off (a wrong pose, e.g. a turned twin).
   They are counted (``gross_pct`` in the report) and left out of everything below: they are the divergence
   detector's business, not the error model's.
3. **Spikes**: frames whose deviation from a running median (``median_frames``) exceeds ``spike_k`` robust
   standard deviations (1.4826 MAD, per axis, pooled over the scans) on any axis; consecutive such frames
   form one spike. Rate per second, range of durations, of peak magnitudes (translation, rotation), and the
   per-axis RMS of the translation direction. Spike frames are replaced by the running median for step 4.
4. **Offset, jitter, bias**: the mean residual per axis over all scans is the constant offset; the
   autocovariance of the rest (pooled over scans, lags 0..``max_lag_s``) is fitted per axis with the model's
   two processes, ``C(k) = s_j^2 phi^k + s_b^2 exp(-k dt / tau)``: s_j and phi the AR(1) jitter, s_b and tau
   the Ornstein-Uhlenbeck bias.
5. **Spread**: the relative spread of the per-scan residual std about the pooled one (a uniform factor in
   ``[1 - spread, 1 + spread]`` has std ``spread / sqrt(3)``).

Ranges in the model (AR coefficients, correlation time) are the per-axis fitted values' min..max (the
correlation time over the axes where the bias holds at least a tenth of the variance); spike durations and
magnitudes span the 10th to 90th percentiles (min..max under 10 spikes); missing-span lengths keep the
shortest and the mean (the model draws lengths uniformly).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import median_filter
from scipy.optimize import least_squares

from mlrecon.geometry.transforms import so3_log
from mlrecon.refine.noise import TrackerErrorModel


@dataclasses.dataclass
class Residuals:
    """Tracker residuals of one scan.

    Attributes
    ----------
    t : ndarray
        (N,) frame times, s, uniformly spaced.
    dp : ndarray
        (N, 3) translation error in the camera frame, m (ignored where not valid).
    dw : ndarray
        (N, 3) rotation error, right-multiplied rotation vector in the probe frame, rad.
    valid : ndarray
        (N,) bool: the tracker gave a pose (and the truth is known).
    """

    t: np.ndarray
    dp: np.ndarray
    dw: np.ndarray
    valid: np.ndarray


def residuals(t: np.ndarray, T_est: np.ndarray, valid: np.ndarray, T_true: np.ndarray) -> Residuals:
    """Residuals of estimated poses against the truth at the same frames.

    Parameters
    ----------
    t : ndarray
        (N,) s.
    T_est, T_true : ndarray
        (N, 4, 4) T_C_P, m.
    valid : ndarray
        (N,) bool.
    """
    dp = T_est[:, :3, 3] - T_true[:, :3, 3]
    dw = so3_log(np.swapaxes(T_true[:, :3, :3], 1, 2) @ T_est[:, :3, :3])
    return Residuals(np.asarray(t, float), dp, dw, np.asarray(valid, bool).copy())


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the runs of True in a (N,) bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _acov(segments: list[np.ndarray], max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Pooled autocovariance (max_lag + 1, D) of zero-mean segments (each (L, D)) and the pair counts."""
    dims = segments[0].shape[1]
    num = np.zeros((max_lag + 1, dims))
    cnt = np.zeros(max_lag + 1)
    for x in segments:
        n = x.shape[0]
        for k in range(min(max_lag, n - 1) + 1):
            num[k] += np.sum(x[: n - k] * x[k:], axis=0)
            cnt[k] += n - k
    ok = cnt > 0
    out = np.zeros_like(num)
    out[ok] = num[ok] / cnt[ok, None]
    return out, cnt


def _fit_two_processes(c: np.ndarray, cnt: np.ndarray, dt: float) -> tuple[float, float, float, float]:
    """Fit C(k) = sj^2 phi^k + sb^2 exp(-k dt / tau) to an autocovariance (K,) -> (sj, phi, sb, tau)."""
    k = np.arange(c.size, dtype=float)
    use = cnt > 0
    w = np.sqrt(cnt / cnt.max())[use]
    c0 = max(float(c[0]), 1e-30)

    def model(x: np.ndarray) -> np.ndarray:
        fj, phi, fb, tau = x
        return c0 * (fj * phi**k + fb * np.exp(-k * dt / tau))

    def resid(x: np.ndarray) -> np.ndarray:
        return ((model(x) - c) / c0)[use] * w

    best = None
    for phi0 in (0.1, 0.5, 0.8):
        for tau0 in (0.5, 2.0, 8.0):
            r = least_squares(
                resid,
                x0=[0.5, phi0, 0.5, tau0],
                bounds=([0.0, 0.0, 0.0, 0.3], [1.5, 0.9, 1.5, 120.0]),
            )
            if best is None or r.cost < best.cost:
                best = r
    assert best is not None
    fj, phi, fb, tau = best.x
    return float(np.sqrt(fj * c0)), float(phi), float(np.sqrt(fb * c0)), float(tau)


def fit_error_model(
    scans: Sequence[Residuals],
    spike_k: float = 6.0,
    median_frames: int = 15,
    gross_m: float = 0.03,
    gross_rad: float = float(np.deg2rad(20.0)),
    max_lag_s: float = 5.0,
) -> tuple[TrackerErrorModel, dict[str, Any]]:
    """Fit :class:`TrackerErrorModel` to tracker residuals (steps in the module docstring).

    Parameters
    ----------
    scans : sequence of Residuals
        One per scan, at least one with 2 * ``median_frames`` valid frames.
    spike_k : float
        Spike threshold in robust standard deviations of the deviation from the running median.
    median_frames : int
        Running-median window, frames (odd).
    gross_m, gross_rad : float
        Gross-error thresholds on ``|dp|`` (m) and ``|dw|`` (rad).
    max_lag_s : float
        Longest autocovariance lag fitted, s.

    Returns
    -------
    model : TrackerErrorModel
        The fitted model (offsets included; set them to zero for training).
    report : dict
        Frame counts, per-scan and per-axis figures, in SI units.
    """
    if median_frames < 3 or median_frames % 2 == 0:
        raise ValueError(f"median_frames must be odd and at least 3, got {median_frames}")
    dts = [float(np.median(np.diff(s.t))) for s in scans if len(s.t) > 1]
    if not dts:
        raise ValueError("no scan has two frames")
    dt = float(np.median(dts))
    tracked_s = 0.0
    gap_lengths: list[int] = []
    n_gross = n_valid = 0
    pieces: list[tuple[int, np.ndarray]] = []  # (scan index, (L, 6) residual of one usable segment)
    for i, s in enumerate(scans):
        v = s.valid.copy()
        if not v.any():
            continue
        a, b = int(np.argmax(v)), len(v) - int(np.argmax(v[::-1]))
        tracked_s += (b - a) * dt
        gap_lengths += [stop - start for start, stop in _runs(~v[a:b])]
        x = np.concatenate([s.dp, s.dw], axis=1)
        gross = v & ((np.linalg.norm(s.dp, axis=1) > gross_m) | (np.linalg.norm(s.dw, axis=1) > gross_rad))
        n_gross += int(gross.sum())
        n_valid += int(v.sum())
        for start, stop in _runs(v & ~gross):
            if stop - start >= 2 * median_frames:
                pieces.append((i, x[start:stop]))
    if not pieces:
        raise ValueError(f"no run of {2 * median_frames} valid frames without gross errors in the residuals")
    # Spikes: deviation from a running median, in robust standard deviations per axis.
    smooth = [median_filter(x, size=(median_frames, 1), mode="nearest") for _, x in pieces]
    dev = [x - m for (_, x), m in zip(pieces, smooth, strict=True)]
    sigma = 1.4826 * np.median(np.abs(np.concatenate(dev)), axis=0)
    sigma = np.maximum(sigma, 1e-12)
    spikes: list[dict[str, float]] = []
    clean: list[tuple[int, np.ndarray]] = []
    for (i, x), m, d in zip(pieces, smooth, dev, strict=True):
        out = np.abs(d / sigma).max(axis=1) > spike_k
        y = x.copy()
        for start, stop in _runs(out):
            seg = d[start:stop]
            peak = int(np.argmax(np.linalg.norm(seg[:, :3], axis=1)))
            spikes.append(
                {
                    "frames": stop - start,
                    "m": float(np.linalg.norm(seg[:, :3], axis=1).max()),
                    "rad": float(np.linalg.norm(seg[:, 3:], axis=1).max()),
                    "x": float(abs(seg[peak, 0])),
                    "y": float(abs(seg[peak, 1])),
                    "z": float(abs(seg[peak, 2])),
                }
            )
            y[start:stop] = m[start:stop]
        clean.append((i, y))
    allc = np.concatenate([y for _, y in clean])
    offset = allc.mean(axis=0)
    centred = [y - offset for _, y in clean]
    max_lag = max(1, int(round(max_lag_s / dt)))
    c, cnt = _acov(centred, max_lag)
    fits = [_fit_two_processes(c[:, j], cnt, dt) for j in range(6)]
    sj = np.array([f[0] for f in fits])
    phi = np.array([f[1] for f in fits])
    sb = np.array([f[2] for f in fits])
    tau = np.array([f[3] for f in fits])
    # Per-scan spread of the residual std about the pooled std (over the 6 axes, in units of each axis).
    pooled = np.sqrt(np.mean(np.concatenate(centred) ** 2, axis=0))
    per_scan: dict[int, list[np.ndarray]] = {}
    for (i, _), y in zip(clean, centred, strict=True):
        per_scan.setdefault(i, []).append(y)
    ratios = [
        float(np.mean(np.sqrt(np.mean(np.concatenate(ys) ** 2, axis=0)) / np.maximum(pooled, 1e-12)))
        for ys in per_scan.values()
        if sum(len(y) for y in ys) >= 4 * median_frames
    ]
    spread = float(np.clip(np.sqrt(3.0) * np.std(ratios), 0.05, 0.8)) if len(ratios) > 1 else 0.2
    frames_fit = int(allc.shape[0])
    if spikes:
        fr = np.array([s["frames"] for s in spikes], float)
        sm = np.array([s["m"] for s in spikes])
        sr = np.array([s["rad"] for s in spikes])
        ax = np.sqrt(np.mean(np.array([[s["x"], s["y"], s["z"]] for s in spikes]) ** 2, axis=0))
        lo, hi = (10, 90) if len(spikes) >= 10 else (0, 100)
        spike_frames = (max(1, int(np.percentile(fr, lo))), max(1, int(np.ceil(np.percentile(fr, hi)))))
        spike_m = (float(np.percentile(sm, lo)), float(np.percentile(sm, hi)))
        spike_rad = (float(np.percentile(sr, lo)), float(np.percentile(sr, hi)))
        spike_axes = tuple(float(a) for a in ax / max(float(ax.min()), 1e-12))
    else:
        d = TrackerErrorModel()
        spike_frames, spike_m, spike_rad, spike_axes = d.spike_frames, d.spike_m, d.spike_rad, d.spike_axes
    gaps = np.array(gap_lengths, float)
    # The model draws lengths uniformly: keep the shortest and the mean (a few long re-initialisations
    # would otherwise set the upper end and multiply the missing frames).
    gap_frames = (
        (int(gaps.min()), max(int(gaps.min()), int(round(2 * gaps.mean() - gaps.min()))))
        if gaps.size
        else TrackerErrorModel().gap_frames
    )
    # The correlation time is only defined where the bias carries a share of the variance.
    share = sb**2 / np.maximum(sj**2 + sb**2, 1e-30)
    taus = tau[share >= 0.1]
    tau_range = (float(taus.min()), float(taus.max())) if taus.size else TrackerErrorModel().bias_tau_s
    model = TrackerErrorModel(
        jitter_m=(float(sj[0]), float(sj[1]), float(sj[2])),
        jitter_rot_rad=(float(sj[3]), float(sj[4]), float(sj[5])),
        jitter_ar=(float(phi[:3].min()), float(phi[:3].max())),
        jitter_ar_rot=(float(phi[3:].min()), float(phi[3:].max())),
        bias_m=(float(sb[0]), float(sb[1]), float(sb[2])),
        bias_rot_rad=(float(sb[3]), float(sb[4]), float(sb[5])),
        bias_tau_s=tau_range,
        offset_m=(float(offset[0]), float(offset[1]), float(offset[2])),
        offset_rot_rad=(float(offset[3]), float(offset[4]), float(offset[5])),
        spike_rate_hz=len(spikes) / max(tracked_s, 1e-9),
        spike_frames=spike_frames,
        spike_m=spike_m,
        spike_rad=spike_rad,
        spike_axes=spike_axes,  # type: ignore[arg-type]
        gap_rate_hz=len(gap_lengths) / max(tracked_s, 1e-9),
        gap_frames=gap_frames,
        spread=spread,
    )
    report = {
        "dt_s": dt,
        "scans": len(scans),
        "tracked_s": tracked_s,
        "valid_frames": n_valid,
        "frames_fitted": frames_fit,
        "gross_pct": 100.0 * n_gross / max(n_valid, 1),
        "spikes": len(spikes),
        "gaps": len(gap_lengths),
        "gap_frames_mean": float(gaps.mean()) if gaps.size else 0.0,
        "robust_sigma_dev": sigma.tolist(),
        "per_axis": {
            "jitter_std": sj.tolist(),
            "jitter_ar": phi.tolist(),
            "bias_std": sb.tolist(),
            "bias_tau_s": tau.tolist(),
            "bias_share": share.tolist(),
            "offset": offset.tolist(),
            "residual_std": pooled.tolist(),
        },
        "scan_std_ratios": ratios,
    }
    return model, report


def residuals_from_recording(
    path: Path, estimate: str = "/probe/pose/tracked", truth: str = "/truth/probe_pose"
) -> Residuals:
    """Residuals of ``estimate`` against ``truth`` (interpolated at the estimate's times) in a recording.

    Frames where the estimate is missing or the truth is not known are marked not valid.
    """
    from mlrecon.cli.eval_poses import load_pose_series
    from mlrecon.eval.poses import interpolate_truth

    est = load_pose_series(path, estimate)
    Tt, ok = interpolate_truth(load_pose_series(path, truth), est.t_ns)
    return residuals(est.t_ns * 1e-9, est.T, est.valid & ok, Tt)


def _git_head(repo: Path) -> str:
    """The commit checked out in ``repo`` read from .git (no subprocess), or "" outside a checkout."""
    git = repo / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        loose = git / ref
        if loose.is_file():
            return loose.read_text().strip()
        for line in (git / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split(" ", 1)[0]
    except OSError:
        pass
    return ""


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mlrecon.refine.fit OUT.json REC.mcap...``: fit the model to the tracked poses of the
    recordings (outputs of the tracking chain, with /truth/probe_pose) and write the JSON that
    :func:`mlrecon.refine.noise.fitted_error_model` reads (key ``model``: the fit without its constant
    offsets; key ``fit``: the fit as is)."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m mlrecon.refine.fit", description=main.__doc__)
    p.add_argument("out", type=Path, help="JSON file to write")
    p.add_argument("recordings", type=Path, nargs="+", help="chain outputs with tracked and truth poses")
    p.add_argument("--note", default="", help="free text stored with the fit (what the recordings are)")
    a = p.parse_args(argv)
    scans = [residuals_from_recording(r) for r in a.recordings]
    model, report = fit_error_model(scans)
    repo = Path(__file__).resolve().parents[2]
    commit = _git_head(repo)
    # The constant offsets stay in "fit" only: no filter of the pose stream can see them (see the module
    # docstring of mlrecon.refine.noise), so the training and benchmark model leaves them out.
    zero = (0.0, 0.0, 0.0)
    doc = {
        "model": dataclasses.replace(model, offset_m=zero, offset_rot_rad=zero).to_dict(),
        "fit": model.to_dict(),
        "report": report,
        "recordings": [r.name for r in a.recordings],
        "commit": commit,
        "note": a.note,
    }
    a.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(report["per_axis"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
