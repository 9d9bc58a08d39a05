"""Temporal calibration: the lag between an ultrasound stream and a pose stream.

Signals (PLUS's ``vtkPlusTemporalCalibrationAlgo`` method):

* fixed (video): :func:`line_position_signal` finds a bright line (a water-tank bottom, a flat surface) in
  each B-mode frame: on evenly spaced vertical scanlines the brightest run above half the scanline's peak
  gives a centre-of-gravity row; a robust straight-line fit through them gives the line's row at the
  middle column (pixels).
* moving (poses): :func:`principal_motion_signal` projects the probe positions on their first principal
  axis (metres or mm, whatever the poses are in).

Both are normalised (zero mean, unit standard deviation over the overlap), resampled on a common 1 ms grid
and compared by normalised cross-correlation (equivalently, sum of squared differences of the normalised
signals) for lags up to ``max_lag_s``: coarse steps of one video frame period, then 1 ms steps around the
best coarse lag. Both signs of the moving signal are tried (the motion axis has no preferred direction).

Sign convention: the returned ``lag_s`` is PLUS's ``TrackerLagSec``: the fixed signal at time ``t`` matches
the moving signal at ``t + lag_s``. If the pose stream's timestamps are late by ``L`` (an event at true
time ``s`` is stamped ``s + L``), ``lag_s = L``. MLRecon's channel convention (a US frame acquired at
true time ``t`` is logged at ``t + us_lag``) is ``us_lag = -lag_s`` when the pose stream is on time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mlrecon.errors import UserError

N_SCANLINES = 40
MIN_SCANLINES = 5
PEAK_FRACTION = 0.5


def scanline_peak(profile: np.ndarray) -> float | None:
    """Centre of gravity (index) of the largest-area run above half the profile's maximum, or None."""
    p = np.asarray(profile, float)
    if p.size == 0 or p.max() <= 0:
        return None
    above = p >= PEAK_FRACTION * p.max()
    edges = np.diff(np.concatenate([[0], above.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    if len(starts) == 0:
        return None
    areas = np.array([p[s:e].sum() for s, e in zip(starts, ends, strict=True)])
    k = int(np.argmax(areas))
    s, e = starts[k], ends[k]
    w = p[s:e]
    return float((np.arange(s, e) * w).sum() / w.sum())


def robust_line_fit(x: np.ndarray, y: np.ndarray, iterations: int = 5, k: float = 2.5) -> tuple[float, float]:
    """``y = a x + b`` by least squares, iteratively dropping points farther than ``k`` robust sigmas."""
    keep = np.ones(len(x), bool)
    a, b = 0.0, float(np.median(y))
    for _ in range(iterations):
        if keep.sum() < 2:
            break
        a, b = np.polyfit(x[keep], y[keep], 1)
        r = y - (a * x + b)
        s = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep]))) + 1e-6
        new = np.abs(r) <= k * max(s, 0.5)
        if np.array_equal(new, keep):
            break
        keep = new
    return float(a), float(b)


def line_position(image: np.ndarray, clip: tuple[int, int, int, int] | None = None) -> float | None:
    """Row (pixels) of the bright line at the clip rectangle's middle column, or None if not found.

    Parameters
    ----------
    image : np.ndarray
        ``(H, W)`` B-mode frame.
    clip : (x, y, w, h), optional
        Clip rectangle in pixels; the whole frame by default.
    """
    img = np.asarray(image, float)
    h, w = img.shape[:2]
    x0, y0, cw, ch = clip if clip is not None else (0, 0, w, h)
    x0, y0 = max(0, x0), max(0, y0)
    cw, ch = min(cw, w - x0), min(ch, h - y0)
    if cw < 2 or ch < 2:
        return None
    cols = x0 + np.round(np.linspace(0, cw - 1, N_SCANLINES)).astype(int)
    xs, ys = [], []
    for c in cols:
        pk = scanline_peak(img[y0 : y0 + ch, c])
        if pk is not None:
            xs.append(float(c))
            ys.append(y0 + pk)
    if len(xs) < MIN_SCANLINES:
        return None
    a, b = robust_line_fit(np.array(xs), np.array(ys))
    return a * (x0 + 0.5 * cw) + b


def line_position_signal(
    images: np.ndarray, timestamps: np.ndarray, clip: tuple[int, int, int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Fixed signal: ``(times (k,) s, line rows (k,) px)`` for the frames where a line was found."""
    t_out, v_out = [], []
    for img, t in zip(images, timestamps, strict=True):
        v = line_position(img, clip)
        if v is not None and np.isfinite(t):
            t_out.append(float(t))
            v_out.append(v)
    return np.array(t_out), np.array(v_out)


def principal_motion_signal(positions: np.ndarray) -> np.ndarray:
    """Moving signal: ``(N, 3)`` positions projected on their first principal axis, ``(N,)``."""
    p = np.asarray(positions, float)
    c = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return c @ vt[0]


@dataclass
class LagResult:
    """Best lag (PLUS ``TrackerLagSec`` convention), its correlation, and the correlation curves."""

    lag_s: float
    correlation: float
    coarse_lags_s: np.ndarray
    coarse_corr: np.ndarray
    fine_lags_s: np.ndarray
    fine_corr: np.ndarray
    inverted: bool


def _normalise(x: np.ndarray) -> np.ndarray:
    s = x.std()
    return (x - x.mean()) / s if s > 1e-12 else x - x.mean()


def _corr_at(fixed: np.ndarray, moving: np.ndarray, shift: int, min_overlap: int) -> float:
    """Normalised correlation of ``fixed[i]`` with ``moving[i + shift]`` over their overlap."""
    n = len(fixed)
    i0, i1 = max(0, -shift), min(n, len(moving) - shift)
    if i1 - i0 < min_overlap:
        return -np.inf
    a = _normalise(fixed[i0:i1])
    b = _normalise(moving[i0 + shift : i1 + shift])
    return float((a * b).mean())


def estimate_lag(
    fixed_t: np.ndarray,
    fixed_v: np.ndarray,
    moving_t: np.ndarray,
    moving_v: np.ndarray,
    max_lag_s: float = 2.0,
    resolution_s: float = 0.001,
) -> LagResult:
    """Lag between a fixed and a moving signal by coarse-to-fine cross-correlation.

    Parameters
    ----------
    fixed_t, fixed_v : np.ndarray
        ``(n,)`` fixed signal times (s, increasing) and values.
    moving_t, moving_v : np.ndarray
        ``(m,)`` moving signal.
    max_lag_s : float
        Largest |lag| searched, seconds.
    resolution_s : float
        Resampling step and fine search step, seconds.

    Returns
    -------
    LagResult
        ``lag_s``: fixed(t) best matches moving(t + lag_s).

    Raises
    ------
    UserError
        If the signals are too short, overlap too little, or do not vary.
    """
    fo, mo = np.argsort(fixed_t), np.argsort(moving_t)
    ft, fv = np.asarray(fixed_t, float)[fo], np.asarray(fixed_v, float)[fo]
    mt, mv = np.asarray(moving_t, float)[mo], np.asarray(moving_v, float)[mo]
    if len(ft) < 4 or len(mt) < 4:
        raise UserError(
            f"temporal calibration needs at least 4 samples per signal (fixed {len(ft)}, moving {len(mt)})"
        )
    if np.ptp(fv) <= 1e-12 or np.ptp(mv) <= 1e-12:
        raise UserError("temporal calibration signal does not vary (the probe or the line did not move)")
    t0 = max(ft[0], mt[0] - max_lag_s)
    t1 = min(ft[-1], mt[-1] + max_lag_s)
    if t1 - t0 < 4 * max(np.median(np.diff(ft)), resolution_s):
        raise UserError(
            f"fixed ({ft[0]:.3f}-{ft[-1]:.3f} s) and moving ({mt[0]:.3f}-{mt[-1]:.3f} s) signals "
            "barely overlap"
        )
    grid_f = np.arange(ft[0], ft[-1] + resolution_s / 2, resolution_s)
    grid_m = np.arange(mt[0], mt[-1] + resolution_s / 2, resolution_s)
    f_res = np.interp(grid_f, ft, fv)
    m_res = np.interp(grid_m, mt, mv)
    # Index offset between the grids: fixed sample i is at grid_f[i]; moving sample j at grid_m[j].
    base = (grid_f[0] - grid_m[0]) / resolution_s
    min_overlap = max(8, int(0.25 * len(f_res)))
    max_steps = int(round(max_lag_s / resolution_s))
    period = float(np.median(np.diff(ft)))
    coarse_step = max(1, int(round(period / resolution_s)))

    def scan(sig: np.ndarray, steps: np.ndarray) -> np.ndarray:
        return np.array([_corr_at(f_res, sig, int(round(base + s)), min_overlap) for s in steps])

    best: tuple[float, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool] | None = None
    for inverted in (False, True):
        sig = -m_res if inverted else m_res
        coarse = np.arange(-max_steps, max_steps + 1, coarse_step)
        cc = scan(sig, coarse)
        if not np.isfinite(cc).any():
            continue
        c_best = int(coarse[int(np.argmax(cc))])
        fine = np.arange(
            max(-max_steps, c_best - 3 * coarse_step), min(max_steps, c_best + 3 * coarse_step) + 1
        )
        fc = scan(sig, fine)
        k = int(np.argmax(fc))
        cand = (
            float(fc[k]),
            float(fine[k] * resolution_s),
            coarse * resolution_s,
            cc,
            fine * resolution_s,
            fc,
            inverted,
        )
        if best is None or cand[0] > best[0]:
            best = cand
    if best is None:
        raise UserError("fixed and moving signals do not overlap enough at any lag within the search range")
    corr, lag, cl, cc, fl, fc, inv = best
    return LagResult(lag, corr, cl, cc, fl, fc, inv)
