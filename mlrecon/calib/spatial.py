"""Image-to-probe calibration from segmented N-wire dots.

Pipeline (the PLUS fCal method, then a refinement):

1. For each frame the segmented dots give the diagonal wire's point in the Phantom frame
   (:meth:`NWireGeometry.middle_points_phantom`), mapped to the Probe frame with
   ``T_Probe_Phantom = (T_Reference_Probe)^-1 T_Reference_Phantom``.
2. :func:`fit_image_to_probe_lsq`: each row of ImageToProbe by linear least squares on the middle-wire
   correspondences, iteratively dropping equations whose residual is more than 3 standard deviations from
   the mean (PLUS's ``LSQRMinimize``); the third column is completed as the normalised cross product of
   the first two, scaled to their mean length.
3. :func:`fit_and_refine`: starting from that, minimise the middle-wire points' 3D error plus
   ``outer_weight`` times the outer-wire dots' 3D distance to their wires. ``outer_weight`` is chosen by
   :func:`select_outer_weight`, K-fold cross-validation over contiguous blocks of *calibration* frames
   (the validation sequence is never used to choose it); 0 means PLUS's least-squares result is kept.

:func:`reprojection_errors_3d` / :func:`plus_error_statistics` compute PLUS's 3D reprojection error
("PRE3D"): for every middle-wire point, the distance between ImageToProbe applied to its pixel position and
its position in the Probe frame from the phantom geometry; mean and standard deviation are taken over the
smallest 95 % of these distances, as ``vtkPlusProbeCalibrationAlgo`` does.
Matrices are millimetres (pixels -> mm for ImageToProbe) as in PLUS files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from mlrecon.calib.nwire import NWireGeometry
from mlrecon.errors import UserError

MIN_EQUATIONS = 8
MIN_FRAMES = 10
#: Candidate outer-wire weights for the cross-validation; 0 is PLUS's least squares (no refinement).
OUTER_WEIGHTS = (0.0, 0.03, 0.1, 0.3, 1.0)
CV_FOLDS = 5


def homogeneous_px(points_px: np.ndarray) -> np.ndarray:
    """``(..., 2)`` pixel points -> ``(..., 4)`` homogeneous ``(u, v, 0, 1)``."""
    p = np.asarray(points_px, float)
    out = np.zeros(p.shape[:-1] + (4,))
    out[..., :2] = p
    out[..., 3] = 1.0
    return out


def middle_points_probe(
    geometry: NWireGeometry, dots_px: np.ndarray, t_probe_phantom: np.ndarray
) -> np.ndarray:
    """Middle-wire points in the Probe frame.

    Parameters
    ----------
    dots_px : np.ndarray
        ``(F, n, 3, 2)`` dots, pixels.
    t_probe_phantom : np.ndarray
        ``(F, 4, 4)`` mm.

    Returns
    -------
    np.ndarray
        ``(F, n, 3)`` mm.
    """
    m_ph = geometry.middle_points_phantom(dots_px)
    return np.einsum("fij,fnj->fni", t_probe_phantom[:, :3, :3], m_ph) + t_probe_phantom[:, None, :3, 3]


def lsq_with_outlier_rejection(
    a: np.ndarray, b: np.ndarray, sigma: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``a x = b``, dropping equations with ``|r - mean(r)| >= sigma std(r)`` until none remain.

    Parameters
    ----------
    a : np.ndarray
        ``(m, k)``.
    b : np.ndarray
        ``(m,)``.

    Returns
    -------
    x : np.ndarray
        ``(k,)``.
    kept : np.ndarray
        ``(m,)`` bool, equations used in the final fit.
    """
    kept = np.ones(len(b), bool)
    x = np.zeros(a.shape[1])
    while True:
        if kept.sum() <= MIN_EQUATIONS:
            raise UserError(
                f"calibration has only {int(kept.sum())} usable equations, more than 8 are needed"
            )
        x = np.linalg.lstsq(a[kept], b[kept], rcond=None)[0]
        r = a[kept] @ x - b[kept]
        mean, std = r.mean(), r.std()
        bad = np.abs(r - mean) >= sigma * std if std > 0 else np.zeros(len(r), bool)
        if not bad.any():
            return x, kept
        idx = np.flatnonzero(kept)
        kept[idx[bad]] = False


def complete_third_column(t: np.ndarray) -> np.ndarray:
    """Set column 2 of a pixels->mm ImageToProbe to ``x cross y`` normalised, scaled to mean(|x|, |y|)."""
    t = np.array(t, float)
    x, y = t[:3, 0], t[:3, 1]
    z = np.cross(x, y)
    z = z / np.linalg.norm(z) * (np.linalg.norm(x) + np.linalg.norm(y)) / 2
    t[:3, 2] = z
    t[3] = [0, 0, 0, 1]
    return t


def fit_image_to_probe_lsq(image_px: np.ndarray, probe_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PLUS's linear least-squares ImageToProbe from middle-wire correspondences.

    Parameters
    ----------
    image_px : np.ndarray
        ``(m, 2)`` middle-wire dots, pixels.
    probe_mm : np.ndarray
        ``(m, 3)`` the same points in the Probe frame, mm.

    Returns
    -------
    t_probe_image : np.ndarray
        ``(4, 4)`` pixels -> mm.
    outlier : np.ndarray
        ``(m,)`` bool: dropped from the fit of at least one row.
    """
    a = homogeneous_px(image_px)[:, [0, 1, 3]]
    t = np.zeros((4, 4))
    outlier = np.zeros(len(a), bool)
    for row in range(3):
        x, kept = lsq_with_outlier_rejection(a, probe_mm[:, row])
        t[row, [0, 1, 3]] = x
        outlier |= ~kept
    return complete_third_column(t), outlier


def reprojection_errors_3d(
    t_probe_image: np.ndarray, image_px: np.ndarray, probe_mm: np.ndarray
) -> np.ndarray:
    """PLUS PRE3D per middle-wire point: ``|T (u, v, 0, 1) - p_probe|`` in mm; ``(...)`` like the inputs."""
    mapped = homogeneous_px(image_px) @ np.asarray(t_probe_image, float).T
    return np.linalg.norm(mapped[..., :3] - probe_mm, axis=-1)


def plus_error_statistics(errors: np.ndarray, keep: float = 0.95) -> tuple[float, float, float]:
    """Mean, population std and max over the smallest ``round(keep * n)`` errors (PLUS ComputePercentile)."""
    e = np.sort(np.asarray(errors, float).ravel())
    k = int(np.floor(len(e) * keep + 0.5))
    if k <= 0:
        raise UserError("no reprojection errors to summarise (no frame was segmented)")
    e = e[:k]
    return float(e.mean()), float(e.std()), float(e[-1])


def _points_to_lines(points: np.ndarray, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Perpendicular offset vectors ``(..., 3)`` from points to lines (broadcasting)."""
    r = points - origins
    return r - (r * dirs).sum(-1, keepdims=True) * dirs


@dataclass
class SpatialCalibrationResult:
    """ImageToProbe (pixels -> mm) and its PLUS-comparable errors."""

    image_to_probe: np.ndarray
    image_to_probe_lsq: np.ndarray
    pre3d_validation_mean_mm: float
    pre3d_validation_std_mm: float
    pre3d_calibration_mean_mm: float
    pre3d_calibration_std_mm: float
    pre3d_validation_lsq_mean_mm: float
    outlier_points: int


def fit_and_refine(
    geometry: NWireGeometry,
    dots_px: np.ndarray,
    t_probe_phantom: np.ndarray,
    outer_weight: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LSQ ImageToProbe with outlier rejection, then the 3D wire-distance refinement.

    The refinement minimises, over a general pixels -> mm ImageToProbe (columns 0, 1, 3), the 3D distance of
    every middle-wire dot to its point on the diagonal wire (Carbajal's middle-wire position) plus
    ``outer_weight`` times the 3D distance of every outer-wire dot to its wire line, on the frames the
    least-squares step did not reject. ``outer_weight`` 0 returns the least-squares result itself (the
    refinement's objective is then the least-squares one); None chooses it by :func:`select_outer_weight`.

    Parameters
    ----------
    dots_px : np.ndarray
        ``(F, n, 3, 2)`` dots, pixels.
    t_probe_phantom : np.ndarray
        ``(F, 4, 4)`` mm.

    Returns
    -------
    t_refined, t_lsq : np.ndarray
        ``(4, 4)`` pixels -> mm.
    outlier_frames : np.ndarray
        ``(F,)`` bool: a middle-wire point of the frame was rejected by the least-squares step.
    """
    f, n = dots_px.shape[:2]
    if f < MIN_FRAMES:
        raise UserError(f"only {f} calibration frames were segmented, at least {MIN_FRAMES} are needed")
    mid_probe = middle_points_probe(geometry, dots_px, t_probe_phantom)
    t_lsq, outlier = fit_image_to_probe_lsq(dots_px[:, :, 1].reshape(-1, 2), mid_probe.reshape(-1, 3))
    outlier_frames = outlier.reshape(f, n).any(axis=1)
    keep = ~outlier_frames
    dots_k = dots_px[keep]
    t_ph_probe = np.linalg.inv(t_probe_phantom[keep])
    hom = homogeneous_px(dots_k.reshape(len(dots_k), -1, 2))
    mid_ph = geometry.middle_points_phantom(dots_k)
    o, d = geometry.wire_lines()
    mid_idx = np.arange(n) * 3 + 1
    outer_idx = np.setdiff1d(np.arange(3 * n), mid_idx)

    def matrix(p: np.ndarray) -> np.ndarray:
        t = np.eye(4)
        t[:3, 0], t[:3, 1], t[:3, 3] = p[0:3], p[3:6], p[6:9]
        return complete_third_column(t)

    def residuals(p: np.ndarray) -> np.ndarray:
        m = np.einsum("fij,jk->fik", t_ph_probe, matrix(p))
        ph = np.einsum("fij,fkj->fki", m, hom)[..., :3]
        r_mid = (ph[:, mid_idx] - mid_ph).ravel()
        r_out = _points_to_lines(ph[:, outer_idx], o[None, outer_idx], d[None, outer_idx]).ravel()
        return np.concatenate([r_mid, outer_weight * r_out])

    if outer_weight is None:
        outer_weight = select_outer_weight(geometry, dots_px, t_probe_phantom)[0]
    if outer_weight <= 0:
        return t_lsq.copy(), t_lsq, np.asarray(outlier_frames, bool)
    p0 = np.concatenate([t_lsq[:3, 0], t_lsq[:3, 1], t_lsq[:3, 3]])
    sol = least_squares(residuals, p0, x_scale="jac", method="lm")
    return matrix(sol.x), t_lsq, np.asarray(outlier_frames, bool)


def select_outer_weight(
    geometry: NWireGeometry,
    dots_px: np.ndarray,
    t_probe_phantom: np.ndarray,
    candidates: tuple[float, ...] = OUTER_WEIGHTS,
    folds: int = CV_FOLDS,
) -> tuple[float, dict[float, float]]:
    """Outer-wire weight of the refinement by cross-validation on the calibration frames only.

    The frames are split into ``folds`` contiguous blocks (neighbouring frames of a sweep are correlated,
    so blocks rather than random frames are held out); for each candidate weight and block, ImageToProbe is
    fitted on the other blocks and PLUS's PRE3D errors of the held-out block are collected. Scores are the
    PRE3D means over all held-out errors (smallest 95 %, as PLUS summarises). The best-scoring weight is
    taken only if it beats weight 0 (PLUS's least squares, the simpler model) by more than one standard
    error of the paired per-point error difference (the "one-standard-error rule"), over the points that
    weight 0's 95 % keeps; otherwise, and when a training split would hold fewer than :data:`MIN_FRAMES`
    frames, the result is 0.

    Parameters
    ----------
    dots_px : np.ndarray
        ``(F, n, 3, 2)`` calibration dots, pixels.
    t_probe_phantom : np.ndarray
        ``(F, 4, 4)`` mm.

    Returns
    -------
    weight : float
    scores : dict
        candidate -> cross-validated PRE3D mean, mm.
    """
    f = dots_px.shape[0]
    blocks = np.array_split(np.arange(f), folds)
    if folds < 2 or min(f - len(b) for b in blocks) < MIN_FRAMES:
        return 0.0, {}
    held: dict[float, list[np.ndarray]] = {w: [] for w in candidates}
    for block in blocks:
        train = np.setdiff1d(np.arange(f), block)
        mid = middle_points_probe(geometry, dots_px[block], t_probe_phantom[block])
        for w in candidates:
            try:
                t, _, _ = fit_and_refine(geometry, dots_px[train], t_probe_phantom[train], outer_weight=w)
            except UserError:
                return 0.0, {}
            held[w].append(reprojection_errors_3d(t, dots_px[block][:, :, 1], mid).ravel())
    errs = {w: np.concatenate(e) for w, e in held.items()}
    scores = {w: plus_error_statistics(e)[0] for w, e in errs.items()}
    best = min(candidates, key=lambda w: (scores[w], w))
    if best == 0.0 or 0.0 not in errs:
        return float(best), scores
    base = errs[0.0]
    kept = np.argsort(base)[: int(np.floor(len(base) * 0.95 + 0.5))]
    diff = errs[best][kept] - base[kept]
    se = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else np.inf
    return (float(best) if diff.mean() < -se else 0.0), scores


def relabel(dots_px: np.ndarray, flip_patterns: bool, flip_wires: bool) -> np.ndarray:
    """Reverse the pattern order (top line = last N-wire) and/or the wire order within each line."""
    d = dots_px
    if flip_patterns:
        d = d[:, ::-1]
    if flip_wires:
        d = d[:, :, ::-1]
    return np.ascontiguousarray(d)


def choose_labeling(
    geometry: NWireGeometry, dots_px: np.ndarray, t_probe_phantom: np.ndarray, margin: float = 0.7
) -> tuple[bool, bool, dict[str, float]]:
    """Pick how image lines/dots map to the phantom's N-wires from the data.

    PLUS labels the top line as the first N-wire and the dot with the largest ``u`` as wire 1, which holds
    for its usual probe placement. A probe held the other way round (or a mirrored image) reverses either
    order; the wrong labelling gives inconsistent middle-wire points. Each of the four labellings is fitted
    by least squares on the calibration frames; PLUS's is kept unless another one's calibration PRE3D is
    below ``margin`` times it.

    Returns
    -------
    flip_patterns, flip_wires : bool
    scores : dict
        Calibration PRE3D mean (mm) per labelling (``inf`` where the fit failed).
    """
    scores: dict[str, float] = {}
    best = (False, False)
    for fp in (False, True):
        for fw in (False, True):
            d = relabel(dots_px, fp, fw)
            try:
                mid = middle_points_probe(geometry, d, t_probe_phantom)
                t, _ = fit_image_to_probe_lsq(d[:, :, 1].reshape(-1, 2), mid.reshape(-1, 3))
                score = plus_error_statistics(reprojection_errors_3d(t, d[:, :, 1], mid))[0]
            except (UserError, np.linalg.LinAlgError):
                score = float("inf")
            wires = "left-to-right" if fw else "right-to-left"
            scores[f"{'bottom' if fp else 'top'}-first/{wires}"] = score
    default = scores["top-first/right-to-left"]
    order = [(False, True), (True, False), (True, True)]
    keys = ["top-first/left-to-right", "bottom-first/right-to-left", "bottom-first/left-to-right"]
    alt = min(range(3), key=lambda i: scores[keys[i]])
    if scores[keys[alt]] < margin * default:
        best = order[alt]
    return best[0], best[1], scores
