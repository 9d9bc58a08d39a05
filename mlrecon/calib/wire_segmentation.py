"""Wire-dot candidates in a B-mode frame, as PLUS's ``PlusFidSegmentation`` finds them.

Steps (all inside the clip rectangle, pixel units derived from ``ApproximateSpacingMmPerPixel``):

1. Remove elongated bright structures: for bars at 0, 45, 90 and 135 degrees (length ``2 b + 1`` with
   ``b = round(MorphologicalOpeningBarSizeMm / spacing)``), subtract the grey opening by the bar.
2. Keep blobs at least a disk wide: grey opening by a disk of radius ``round(CircleRadiusMm / spacing)``.
3. Threshold at ``min + round((max - min) * ThresholdImagePercent / 100)``.
4. 8-connected clusters; each gives a dot at its intensity-weighted centroid with intensity
   ``sum(value) / 255``; dots closer than 8 px to the clip rectangle are dropped; the brightest
   ``NumberOfMaximumFiducialPointCandidates`` are kept.

Diagonal min/max filters are computed by shearing the image so that diagonals become columns, then one
1D filter: the same result as a 2D filter with a diagonal footprint, far faster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from mlrecon.errors import UserError

MIN_WINDOW_DIST = 8


@dataclass(frozen=True)
class SegmentationParams:
    """PLUS ``<Segmentation>`` parameters used here (lengths in mm, rectangle in pixels)."""

    spacing_mm_per_px: float = 0.078
    circle_radius_mm: float = 0.27
    bar_size_mm: float = 2.0
    clip_origin: tuple[int, int] = (27, 27)
    clip_size: tuple[int, int] = (766, 562)
    threshold_percent: float = 10.0
    max_candidates: int = 20
    collinear_max_distance_mm: float = 0.6
    min_theta_deg: float = -70.0
    max_theta_deg: float = 70.0
    max_line_pair_distance_error_percent: float = 10.0
    angle_tolerance_deg: float = 10.0
    max_angle_difference_deg: float = 10.0
    max_line_shift_mm: float = 10.0
    use_original_intensity: bool = False
    full_frame: bool = False

    @classmethod
    def from_config(cls, seg: dict[str, object], name: str = "config") -> SegmentationParams:
        """From :attr:`PlusConfig.segmentation` (PLUS's defaults for absent attributes)."""

        def num(key: str, default: float) -> float:
            v = seg.get(key, default)
            if isinstance(v, (int, float)):
                return float(v)
            raise UserError(f"{name}: Segmentation {key} is {v!r}, expected one number")

        def pair(key: str, default: tuple[int, int]) -> tuple[int, int]:
            v = seg.get(key)
            if v is None:
                return default
            arr = np.atleast_1d(np.asarray(v, dtype=object))
            try:
                vals = [int(round(float(x))) for x in arr]
            except (TypeError, ValueError) as e:
                raise UserError(f"{name}: Segmentation {key} is {v!r}, expected two numbers") from e
            if len(vals) != 2:
                raise UserError(f"{name}: Segmentation {key} has {len(vals)} numbers, expected 2")
            return (vals[0], vals[1])

        d = cls()
        spacing = num("ApproximateSpacingMmPerPixel", d.spacing_mm_per_px)
        if spacing <= 0:
            raise UserError(f"{name}: Segmentation ApproximateSpacingMmPerPixel must be positive")
        return cls(
            spacing_mm_per_px=spacing,
            circle_radius_mm=num("MorphologicalOpeningCircleRadiusMm", d.circle_radius_mm),
            bar_size_mm=num("MorphologicalOpeningBarSizeMm", d.bar_size_mm),
            clip_origin=pair("ClipRectangleOrigin", d.clip_origin),
            clip_size=pair("ClipRectangleSize", d.clip_size),
            threshold_percent=num("ThresholdImagePercent", d.threshold_percent),
            max_candidates=int(num("NumberOfMaximumFiducialPointCandidates", d.max_candidates)),
            collinear_max_distance_mm=num(
                "CollinearPointsMaxDistanceFromLineMm", d.collinear_max_distance_mm
            ),
            min_theta_deg=num("MinThetaDegrees", d.min_theta_deg),
            max_theta_deg=num("MaxThetaDegrees", d.max_theta_deg),
            max_line_pair_distance_error_percent=num(
                "MaxLinePairDistanceErrorPercent", d.max_line_pair_distance_error_percent
            ),
            angle_tolerance_deg=num("AngleToleranceDegrees", d.angle_tolerance_deg),
            max_angle_difference_deg=num("MaxAngleDifferenceDegrees", d.max_angle_difference_deg),
            max_line_shift_mm=num("MaxLineShiftMm", d.max_line_shift_mm),
            use_original_intensity=str(
                seg.get("UseOriginalImageIntensityForDotIntensityScore", "FALSE")
            ).upper()
            in ("TRUE", "1"),
            full_frame="ClipRectangleOrigin" not in seg or "ClipRectangleSize" not in seg,
        )

    @property
    def bar_px(self) -> int:
        return int(np.floor(self.bar_size_mm / self.spacing_mm_per_px + 0.5))

    @property
    def circle_px(self) -> int:
        return int(np.floor(self.circle_radius_mm / self.spacing_mm_per_px + 0.5))

    def roi(self, width: int, height: int) -> tuple[int, int, int, int]:
        """Clip rectangle ``(x0, y0, x1, y1)`` (x1, y1 exclusive), kept a bar length inside the frame as PLUS
        does; the whole frame when ``full_frame`` (no clip rectangle configured)."""
        if self.full_frame:
            return (0, 0, width, height)
        b = self.bar_px
        x0, y0 = self.clip_origin
        x1, y1 = x0 + self.clip_size[0], y0 + self.clip_size[1]
        if width < 2 * b + 1 or height < 2 * b + 1:
            return (0, 0, 0, 0)
        x0, x1 = sorted((x0, x1))
        y0, y1 = sorted((y0, y1))
        x0 = min(max(x0, b + 1), width - b - 1)
        y0 = min(max(y0, b + 1), height - b - 1)
        x1 = min(max(x1, x0), width - b - 1)
        y1 = min(max(y1, y0), height - b - 1)
        return (x0, y0, x1, y1)


def _shear(img: np.ndarray, sign: int, fill: int) -> np.ndarray:
    """Shift row ``r`` right by ``r`` (``sign`` > 0) or ``H - 1 - r`` columns; ``(H, W + H)``.

    Done with one flat reshape: writing rows of length ``W + H + 1`` and reading them back with length
    ``W + H`` shifts row ``r`` by ``r``.
    """
    if sign < 0:
        return _shear(img[::-1], 1, fill)[::-1]
    h, w = img.shape
    n = w + h
    p = np.full((h, n + 1), fill, img.dtype)
    p[:, :w] = img
    return p.ravel()[: h * n].reshape(h, n)


def _unshear(sheared: np.ndarray, w: int, sign: int) -> np.ndarray:
    """Inverse of :func:`_shear`: ``(H, W + H)`` -> ``(H, W)``."""
    if sign < 0:
        return _unshear(sheared[::-1], w, 1)[::-1]
    h, n = sheared.shape
    q = np.empty(h * (n + 1), sheared.dtype)
    q[: h * n] = sheared.ravel()
    return q.reshape(h, n + 1)[:, :w]


def line_filter(img: np.ndarray, half: int, angle_deg: int, op: str) -> np.ndarray:
    """Grey erosion (``op="min"``) or dilation (``"max"``) by a ``2 half + 1`` bar at 0/45/90/135 degrees.

    ``angle_deg`` 45 is the bar through ``(r + k, c - k)`` (rising to the right on screen), 135 through
    ``(r + k, c + k)``. Pixels beyond the image count as neutral.
    """
    f = ndimage.minimum_filter1d if op == "min" else ndimage.maximum_filter1d
    fill = 255 if op == "min" else 0
    size = 2 * half + 1
    if angle_deg == 0:
        return f(img, size, axis=1, mode="constant", cval=fill)
    if angle_deg == 90:
        return f(img, size, axis=0, mode="constant", cval=fill)
    # 45 degrees: c + r is constant along the bar, so shift row r by +r; 135: c - r, shift by (H - 1 - r).
    sign = 1 if angle_deg == 45 else -1
    s = _shear(img, sign, fill)
    s = f(s, size, axis=0, mode="constant", cval=fill)
    return _unshear(s, img.shape[1], sign)


def _roi_mask(shape: tuple[int, int], roi: tuple[int, int, int, int]) -> np.ndarray:
    m = np.zeros(shape, bool)
    x0, y0, x1, y1 = roi
    m[y0:y1, x0:x1] = True
    return m


def disk(radius: int) -> np.ndarray:
    """``(2 r + 1, 2 r + 1)`` bool disk footprint (``x^2 + y^2 <= r^2``)."""
    y, x = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    return (x * x + y * y) <= radius * radius


def disk_filter(img: np.ndarray, radius: int, op: str) -> np.ndarray:
    """Grey erosion (``"min"``) / dilation (``"max"``) by :func:`disk` as row-wise 1D filters.

    The disk is a stack of horizontal segments (half-width ``floor(sqrt(r^2 - dy^2))`` at row offset
    ``dy``): a 1D filter per distinct width, shifted by ``dy`` and combined; equal to the 2D filter.
    """
    f = ndimage.minimum_filter1d if op == "min" else ndimage.maximum_filter1d
    comb = np.minimum if op == "min" else np.maximum
    fill = 255 if op == "min" else 0
    h = img.shape[0]
    by_width: dict[int, np.ndarray] = {}
    out = np.full(img.shape, fill, img.dtype)
    for dy in range(-radius, radius + 1):
        half = int(np.floor(np.sqrt(radius * radius - dy * dy) + 1e-9))
        if half not in by_width:
            by_width[half] = f(img, 2 * half + 1, axis=1, mode="constant", cval=fill)
        row = by_width[half]
        # out[r] combines row[r + dy]; rows beyond the image are neutral.
        if dy >= 0:
            out[: h - dy] = comb(out[: h - dy], row[dy:])
        else:
            out[-dy:] = comb(out[-dy:], row[: h + dy])
    return out


def morphological_filter(image: np.ndarray, params: SegmentationParams) -> np.ndarray:
    """Steps 1-2: bar top-hats in four directions, then a disk opening; ``(H, W)`` uint8, zero outside ROI."""
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise UserError(f"wire segmentation needs 8-bit single-channel frames, got {img.dtype} {img.shape}")
    h, w = img.shape
    roi = params.roi(w, h)
    if roi[2] <= roi[0] or roi[3] <= roi[1]:
        return np.zeros_like(img)
    # Only the clip rectangle plus one bar length around it matters: process that crop (of the frame padded
    # with zeros, which only a full-frame rectangle reaches).
    b = params.bar_px
    pad = b + 1
    padded = np.pad(img, pad) if params.full_frame else img
    off = pad if params.full_frame else 0
    x0, y0, x1, y1 = (v + off for v in roi)
    ph, pw = padded.shape
    cy0, cx0 = max(0, y0 - b - 1), max(0, x0 - b - 1)
    cy1, cx1 = min(ph, y1 + b + 1), min(pw, x1 + b + 1)
    crop_roi = (x0 - cx0, y0 - cy0, x1 - cx0, y1 - cy0)
    mask = _roi_mask((cy1 - cy0, cx1 - cx0), crop_roi)
    work = padded[cy0:cy1, cx0:cx1].copy()
    zero = np.zeros((), np.uint8)
    for angle in (0, 45, 90, 135):
        eroded = np.where(mask, line_filter(work, b, angle, "min"), zero)
        dilated = np.where(mask, line_filter(eroded, b, angle, "max"), zero)
        work = np.where(work > dilated, work - dilated, zero)
    eroded = np.where(mask, disk_filter(work, params.circle_px, "min"), zero)
    opened = np.where(mask, disk_filter(eroded, params.circle_px, "max"), zero)
    out = np.zeros_like(padded)
    out[cy0:cy1, cx0:cx1] = opened
    return out[off : off + h, off : off + w]


def threshold(work: np.ndarray, percent: float) -> np.ndarray:
    """Step 3: zero pixels below ``min + round((max - min) * percent / 100)``."""
    lo, hi = int(work.min()), int(work.max())
    t = lo + int(np.floor((hi - lo) * percent / 100.0 + 0.5))
    return np.where(work < t, 0, work).astype(np.uint8)


@dataclass
class Dots:
    """Candidate dots: ``xy`` ``(k, 2)`` pixel centroids (u, v), ``intensity`` ``(k,)``, brightest first."""

    xy: np.ndarray
    intensity: np.ndarray
    too_many: bool = False


def find_dots(image: np.ndarray, params: SegmentationParams) -> Dots:
    """Candidate wire dots of one frame (steps 1-4).

    Parameters
    ----------
    image : np.ndarray
        ``(H, W)`` uint8 B-mode frame (MF orientation, as PLUS requires).

    Returns
    -------
    Dots
    """
    work = threshold(morphological_filter(image, params), params.threshold_percent)
    h, w = work.shape
    x0, y0, x1, y1 = params.roi(w, h)
    labels_n: tuple[np.ndarray, int] = ndimage.label(work > 0, structure=np.ones((3, 3), bool))  # type: ignore[assignment]
    labels, n = labels_n
    if n == 0:
        return Dots(np.zeros((0, 2)), np.zeros(0))
    idx = np.arange(1, n + 1)
    nz = labels > 0
    lab = labels[nz]
    weights = work[nz].astype(float) / 255.0
    rows, cols = np.nonzero(nz)
    total = np.bincount(lab, weights, n + 1)[1:]
    cy = np.bincount(lab, weights * rows, n + 1)[1:] / total
    cx = np.bincount(lab, weights * cols, n + 1)[1:] / total
    ok = (
        (cy >= y0 + MIN_WINDOW_DIST)
        & (cy < y1 - MIN_WINDOW_DIST)
        & (cx >= x0 + MIN_WINDOW_DIST)
        & (cx < x1 - MIN_WINDOW_DIST)
    )
    xy = np.column_stack([cx, cy])[ok]
    inten = np.asarray(total)[ok]
    if params.use_original_intensity and len(xy):
        orig = np.asarray(image, float)[nz] / 255.0
        for k, label in enumerate(idx[ok]):
            sel = lab == label
            d2 = (rows[sel] - xy[k, 1]) ** 2 + (cols[sel] - xy[k, 0]) ** 2
            inten[k] = orig[sel][d2 <= 9.0].sum()
    order = np.argsort(-inten, kind="stable")
    xy, inten = xy[order], inten[order]
    too_many = len(xy) > params.max_candidates
    return Dots(xy[: params.max_candidates], inten[: params.max_candidates], too_many)
