"""Temporal calibration: the lag between an ultrasound stream and a pose stream.

Follows PLUS's ``vtkPlusTemporalCalibrationAlgo`` (with ``vtkPlusLineSegmentationAlgo`` and
``vtkPlusPrincipalMotionDetectionAlgo``):

* fixed (video), :func:`line_position`: inside the clip rectangle (the whole frame by default), 40
  scanlines at columns ``x0 + floor(k (w - 1) / 39)``. On each, the threshold is half the scanline's
  maximum; a peak starts at a pixel above it and ends at the next pixel below it (pixels equal to it
  neither extend nor end a peak; a peak still open at the end of the scanline does not count); the peak
  with the largest intensity sum wins and its position is the intensity centre of gravity of its first
  run of pixels above the threshold. A line is fitted through the peaks by RANSAC (2-point hypotheses,
  inliers within 0.5 px, total least squares on the largest consensus set; every pair is tried, so the
  result is deterministic) and the signal is ``|row|`` of that line at the rectangle's middle column
  ``x0 + w / 2``. Frames with fewer than 5 peaks or a near-vertical line are skipped.
* moving (poses), :func:`principal_motion_signal`: the probe positions projected on their first
  principal axis.
* alignment, :func:`estimate_lag`: for each candidate lag the moving signal is interpolated linearly at
  the video frames' times plus the lag, both signals are normalised (zero mean, unit standard deviation)
  and compared by the sum of squared differences over the video frames. Candidate lags: a coarse pass in
  steps of the mean video frame period over ``[-max_lag, max_lag]``, then a fine pass in ``resolution``
  steps within three frame periods of the coarse optimum. Both signs of the moving signal are tried.

Two variants differ only where PLUS's definition breaks for long searches (``plus_compatible``):

* ``plus_compatible=True`` is PLUS exactly: the fixed signal is restricted to the common time range
  ``[max(f0, m0), min(f1, m1)]`` and the moving one to that range shrunk by ``max_lag`` at both ends; moving
  values past its ends are held constant (``vtkPiecewiseFunction`` clamping); the fixed signal is normalised
  over the frames inside ``[f0 + lag, f1 + lag]``, the interpolated moving one over all frames; the fine grid
  starts at the coarse optimum minus three periods; of the two signs the one with the smaller ``|lag|`` wins.
  Because of the shrinking and clamping it only works when ``max_lag`` is small against the recording
  (PLUS's tool default is 0.5 s; on PLUS's water-tank data 2 s gives +0.95 s instead of -0.065 s).
* the default compares, at each lag, only the video frames whose shifted time lies inside the pose data
  (no clamping; poses within ``max_lag`` outside the video's time range are used), normalises both signals
  over exactly those frames, uses the mean squared difference (the number of frames compared varies), puts
  the fine grid on whole multiples of ``resolution`` and keeps the sign with the better match. It gives the
  same answer for any ``max_lag`` that covers the true lag.

Sign convention: the returned ``lag_s`` is PLUS's ``TrackerLagSec``: the fixed signal at time ``t`` matches
the moving signal at ``t + lag_s``. If the pose stream's timestamps are late by ``L`` (an event at true
time ``s`` is stamped ``s + L``), ``lag_s = L``. MLRecon's channel convention (a US frame acquired at
true time ``t`` is logged at ``t + us_lag``) is ``us_lag = -lag_s`` when the pose stream is on time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from mlrecon.errors import UserError

N_SCANLINES = 40
MIN_SCANLINES = 5
PEAK_FRACTION = 0.5
RANSAC_DELTA_PX = 0.5
MIN_LINE_DIRECTION_X = 0.01
#: PLUS's TemporalCalibration tool's default search range (its ``--max-time-offset-sec``), seconds.
PLUS_DEFAULT_MAX_LAG_S = 0.5


def scanline_peak(profile: np.ndarray) -> float | None:
    """Centre of gravity (index) of the scanline's largest peak above half its maximum, or None.

    Parameters
    ----------
    profile : np.ndarray
        ``(n,)`` intensities along one scanline.

    Returns
    -------
    float or None
        Index (fractional) of the peak, PLUS's ``FindLargestPeak`` + ``ComputeCenterOfGravity``.
    """
    p = np.asarray(profile, float)
    if p.size == 0 or p.max() <= 0:
        return None
    thr = PEAK_FRACTION * p.max()
    above, below = p > thr, p < thr
    # Segment k: the pixels after the k-th "below" pixel up to and including the (k+1)-th. A peak is the
    # above-threshold pixels of a segment; it counts only if the segment is closed by a below pixel.
    seg = np.cumsum(below) - below
    n_closed = int(below.sum())
    areas = np.bincount(seg, weights=np.where(above, p, 0.0), minlength=n_closed + 1)[:n_closed]
    if areas.size == 0 or areas.max() <= 0:
        return None
    k = int(np.argmax(areas))
    start = int(np.flatnonzero(above & (seg == k))[0])
    stop = start + int(np.argmin(above[start:])) if not above[start:].all() else p.size
    w = p[start:stop]
    return float((np.arange(start, stop) * w).sum() / w.sum())


def fit_line_ransac(
    points: np.ndarray, delta: float = RANSAC_DELTA_PX
) -> tuple[np.ndarray, np.ndarray] | None:
    """Line through 2D points by exhaustive 2-point RANSAC and total least squares on the inliers.

    Parameters
    ----------
    points : np.ndarray
        ``(n, 2)`` points ``(x, y)``, pixels.
    delta : float
        Largest distance (pixels) of an inlier from a hypothesis line.

    Returns
    -------
    (centre, direction) or None
        ``(2,)`` a point on the line and ``(2,)`` its unit direction with ``direction[0] >= 0``; None for
        fewer than 2 distinct points.
    """
    pts = np.asarray(points, float)
    n = len(pts)
    if n < 2:
        return None
    i, j = np.triu_indices(n, 1)
    d = pts[j] - pts[i]
    length = np.hypot(d[:, 0], d[:, 1])
    good = length > 0
    if not good.any():
        return None
    i, d, length = i[good], d[good], length[good]
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / length[:, None]
    dist = np.abs(np.einsum("hk,hnk->hn", normal, pts[None, :, :] - pts[i][:, None, :]))
    inliers = dist <= delta
    best = inliers[int(np.argmax(inliers.sum(axis=1)))]
    sel = pts[best]
    centre = sel.mean(axis=0)
    _, _, vt = np.linalg.svd(sel - centre)
    direction = vt[0] if vt[0][0] >= 0 else -vt[0]
    return centre, direction


def clip_region(shape: tuple[int, int], clip: tuple[int, int, int, int] | None) -> tuple[int, int, int, int]:
    """Clip rectangle ``(x, y, w, h)`` fitted into a ``(H, W)`` frame as PLUS does (whole frame if None)."""
    h, w = shape
    if clip is None or clip[2] <= 0 or clip[3] <= 0:
        return (0, 0, w, h)
    x0, y0, cw, ch = clip
    if x0 < 0 or y0 < 0 or x0 >= w or y0 >= h:
        x0, y0 = 0, 0
    cw, ch = min(cw, w - x0), min(ch, h - y0)
    return (x0, y0, cw, ch)


def line_position(image: np.ndarray, clip: tuple[int, int, int, int] | None = None) -> float | None:
    """Row (pixels) of the bright line at the clip rectangle's middle column, or None if not found.

    Parameters
    ----------
    image : np.ndarray
        ``(H, W)`` B-mode frame, PLUS's MF orientation (row 0 at the transducer).
    clip : (x, y, w, h), optional
        Clip rectangle in pixels; the whole frame by default.
    """
    img = np.asarray(image)
    x0, y0, cw, ch = clip_region(img.shape[:2], clip)
    if cw < 2 or ch < 2:
        return None
    spacing = (cw - 1) / (N_SCANLINES - 1)
    cols = x0 + np.floor(spacing * np.arange(N_SCANLINES) + 1e-9).astype(int)
    pts = []
    for c in cols:
        pk = scanline_peak(img[y0 : y0 + ch, c])
        if pk is not None:
            pts.append((float(c), y0 + pk))
    if len(pts) < MIN_SCANLINES:
        return None
    line = fit_line_ransac(np.array(pts))
    if line is None:
        return None
    centre, direction = line
    if direction[0] < MIN_LINE_DIRECTION_X:
        return None
    s = (x0 + 0.5 * cw - centre[0]) / direction[0]
    return float(abs(centre[1] + s * direction[1]))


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
    """Best lag (PLUS ``TrackerLagSec`` convention), its match, and the search curves.

    ``correlation`` is the normalised correlation of the two signals at the best lag (1 - MSD / 2);
    ``rms_error`` is the RMS difference of the normalised signals at the best lag, scaled back to the moving
    signal's unit (mm for PLUS sequences, m for MCAP poses); with ``plus_compatible`` it is PLUS's
    ``CalibrationError``, which is the root of the *sum* of squared differences over the frames instead.
    The curves hold the negated mean squared difference of the normalised signals for each lag tried.
    """

    lag_s: float
    correlation: float
    coarse_lags_s: np.ndarray
    coarse_corr: np.ndarray
    fine_lags_s: np.ndarray
    fine_corr: np.ndarray
    inverted: bool
    rms_error: float = float("nan")
    frames_compared: int = 0


def _std1(x: np.ndarray) -> float:
    return float(np.sqrt(((x - x.mean()) ** 2).sum() / max(len(x) - 1, 1)))


def _normalised(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``x`` with ``ref``'s mean removed, divided by ``ref``'s (n - 1) standard deviation."""
    s = _std1(ref)
    return (x - ref.mean()) / s if s > 1e-10 else x - ref.mean()


class _Matcher:
    """Squared-difference alignment of a fixed and a moving signal at a given lag (see module docstring)."""

    def __init__(self, ft: np.ndarray, fv: np.ndarray, mt: np.ndarray, mv: np.ndarray, plus: bool) -> None:
        self.ft, self.fv, self.mt, self.mv, self.plus = ft, fv, mt, mv, plus
        self.min_frames = max(4, int(np.ceil(0.25 * len(ft))))

    def compare(self, lag: float, sign: float) -> tuple[float, int, float]:
        """``(-mean squared difference, frames compared, moving-signal sd)`` at ``lag``."""
        st = self.ft + lag
        if self.plus:
            fsel = (self.ft >= st[0]) & (self.ft <= st[-1])
            if fsel.sum() < 2:
                return -np.inf, 0, 1.0
            a = _normalised(self.fv, self.fv[fsel])
            r = np.interp(st, self.mt, sign * self.mv)
            b = _normalised(r, r)
            return -float(((a - b) ** 2).mean()), len(st), _std1(r)
        sel = (st >= self.mt[0]) & (st <= self.mt[-1])
        n = int(sel.sum())
        if n < self.min_frames:
            return -np.inf, n, 1.0
        f = self.fv[sel]
        r = np.interp(st[sel], self.mt, sign * self.mv)
        a, b = _normalised(f, f), _normalised(r, r)
        return -float(((a - b) ** 2).mean()), n, _std1(r)

    def scan(self, lags: np.ndarray, sign: float) -> np.ndarray:
        return np.array([self.compare(float(x), sign)[0] for x in lags])


def estimate_lag(
    fixed_t: np.ndarray,
    fixed_v: np.ndarray,
    moving_t: np.ndarray,
    moving_v: np.ndarray,
    max_lag_s: float = 2.0,
    resolution_s: float = 0.001,
    plus_compatible: bool = False,
) -> LagResult:
    """Lag between a fixed and a moving signal by coarse-to-fine squared-difference alignment.

    Parameters
    ----------
    fixed_t, fixed_v : np.ndarray
        ``(n,)`` fixed signal times (s) and values (one per video frame).
    moving_t, moving_v : np.ndarray
        ``(m,)`` moving signal times (s) and values.
    max_lag_s : float
        Largest |lag| searched, seconds.
    resolution_s : float
        Fine search step, seconds.
    plus_compatible : bool
        PLUS's exact definition (time ranges, clamping, grid, sign choice); see the module docstring.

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
    if plus_compatible:
        c0, c1 = max(ft[0], mt[0]), min(ft[-1], mt[-1])
        if c0 + max_lag_s >= c1 - max_lag_s:
            raise UserError(
                f"fixed ({ft[0]:.3f}-{ft[-1]:.3f} s) and moving ({mt[0]:.3f}-{mt[-1]:.3f} s) signals overlap "
                f"less than twice the maximum lag {max_lag_s} s (PLUS's requirement)"
            )
        fs = (ft >= c0) & (ft <= c1)
        ms = (mt >= c0 + max_lag_s) & (mt <= c1 - max_lag_s)
        ft, fv, mt, mv = ft[fs], fv[fs], mt[ms], mv[ms]
        if len(ft) < 4 or len(mt) < 4 or np.ptp(mv) <= 1e-12:
            raise UserError("too few samples in PLUS's common time range")
    if not plus_compatible:
        mt, mv = smooth_moving_signal(mt, mv, resolution_s)
    period = (ft[-1] - ft[0]) / (len(ft) - 1)
    if period <= 0:
        raise UserError("fixed signal timestamps do not increase")
    matcher = _Matcher(ft, fv, mt, mv, plus_compatible)
    coarse = np.arange(-max_lag_s, max_lag_s + 1e-9, min(period, max_lag_s))
    results = []
    for inverted in (False, True):
        sign = -1.0 if inverted else 1.0
        cc = matcher.scan(coarse, sign)
        if not np.isfinite(cc).any():
            continue
        c_best = float(coarse[int(np.argmax(cc))])
        if plus_compatible:
            fine = c_best - 3 * period + resolution_s * np.arange(int(6 * period / resolution_s + 1e-9) + 1)
        else:
            k0 = int(np.ceil((c_best - 3 * period) / resolution_s - 1e-9))
            k1 = int(np.floor((c_best + 3 * period) / resolution_s + 1e-9))
            fine = np.arange(k0, k1 + 1) * resolution_s
            fine = fine[np.abs(fine) <= max_lag_s + 1e-12]
        fc = matcher.scan(fine, sign)
        k = int(np.argmax(fc))
        results.append((float(fc[k]), float(fine[k]), cc, fine, fc, inverted))
    if not results:
        raise UserError("fixed and moving signals do not overlap enough at any lag within the search range")
    if plus_compatible:
        pick = min(results, key=lambda r: abs(r[1]))
    else:
        pick = max(results, key=lambda r: r[0])
    score, lag, cc, fine, fc, inverted = pick
    _, n, sd = matcher.compare(lag, -1.0 if inverted else 1.0)
    rms = float(np.sqrt(max(-score, 0.0) * (n if plus_compatible else 1)) * sd) if n else float("nan")
    return LagResult(lag, 1.0 - 0.5 * -score, coarse, cc, fine, fc, inverted, rms, n)


def smooth_moving_signal(
    times: np.ndarray, values: np.ndarray, resolution_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Moving signal on a ``resolution_s`` grid, Gaussian-smoothed with sigma = its median sample period.

    Linear interpolation of a noisy signal has a noise variance that depends on where the interpolation
    point falls between samples (full at a sample, half midway); with video and tracker rates in a fixed
    ratio that makes the matching cost periodic in the lag and pulls the optimum by a few milliseconds
    (camera-tracked poses with 0.5 mm jitter: +-6 ms). Smoothing over one sample period makes the noise
    level independent of the phase; a symmetric kernel shifts nothing, and it attenuates motion at 1 Hz
    by under 1 %.

    Parameters
    ----------
    times, values : np.ndarray
        ``(m,)`` increasing times (s) and values.
    resolution_s : float
        Grid step, seconds.

    Returns
    -------
    (grid times, smoothed values) : tuple of np.ndarray
    """
    dt = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
    if dt <= 0 or dt < 2 * resolution_s:
        return times, values
    grid = np.arange(times[0], times[-1] + resolution_s / 2, resolution_s)
    grid = grid[grid <= times[-1]]
    fine = np.interp(grid, times, values)
    return grid, gaussian_filter1d(fine, dt / resolution_s, mode="nearest")


def lag_from_poses(
    fixed_t: np.ndarray,
    fixed_v: np.ndarray,
    pose_t: np.ndarray,
    positions: np.ndarray,
    max_lag_s: float = 2.0,
    resolution_s: float = 0.001,
    plus_compatible: bool = False,
) -> LagResult:
    """Lag between a line-position signal and raw probe positions (principal motion taken over PLUS's range).

    Parameters
    ----------
    fixed_t, fixed_v : np.ndarray
        ``(n,)`` video frame times (s) and line rows (px).
    pose_t : np.ndarray
        ``(m,)`` pose times, seconds.
    positions : np.ndarray
        ``(m, 3)`` probe positions (any unit).
    max_lag_s, resolution_s, plus_compatible
        As :func:`estimate_lag`.

    Returns
    -------
    LagResult
    """
    pt, pos = np.asarray(pose_t, float), np.asarray(positions, float).reshape(-1, 3)
    ft = np.asarray(fixed_t, float)
    if len(ft) < 4 or len(pt) < 4:
        raise UserError(
            f"temporal calibration needs at least 4 samples per signal (fixed {len(ft)}, moving {len(pt)})"
        )
    if plus_compatible:
        c0, c1 = max(ft.min(), pt.min()), min(ft.max(), pt.max())
        sel = (pt >= c0 + max_lag_s) & (pt <= c1 - max_lag_s)
    else:
        sel = (pt >= ft.min() - max_lag_s) & (pt <= ft.max() + max_lag_s)
    if sel.sum() < 4:
        raise UserError(
            f"only {int(sel.sum())} poses lie in the time range compared with the video "
            f"({ft.min():.3f}-{ft.max():.3f} s, max lag {max_lag_s} s); at least 4 are needed"
        )
    mv = np.zeros(len(pt))
    mv[sel] = principal_motion_signal(pos[sel])
    if plus_compatible:
        # estimate_lag cuts the same range itself from the common range of all poses and frames.
        return estimate_lag(ft, fixed_v, pt, mv, max_lag_s, resolution_s, True)
    return estimate_lag(ft, fixed_v, pt[sel], mv[sel], max_lag_s, resolution_s, False)
