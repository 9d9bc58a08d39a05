"""Reference-conditioned probe segmentation without clicks (in the spirit of SANSA, without the network).

A :class:`ReferenceAppearance` is built from K reference images of the probe with masks: a smoothed
colour histogram of the probe in a normalised colour space (chromaticity ``r = R/S, g = G/S`` with
``S = R+G+B``, plus a coarse brightness ``S/3``), so that shading changes between the references and the
live view move a colour only along the coarse brightness axis. The background histogram is learnt from the
live frames themselves (all pixels of the first frame, then the pixels away from the last mask, with a
learning rate). A live pixel is probe when its posterior ``pi h_f / (pi h_f + (1 - pi) h_b)`` exceeds one
half; the depth cue keeps only pixels with valid depth in range that stand above the dominant plane of the
scene (the table) by ``min_height_m``; the mask is cleaned by an opening; the largest connected component
(or, given the tracked pose's projected box, the one with most pixels in it) is kept with the others whose
centroids lie within the object's projected size of it (a probe cut in two by the hand).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from mlrecon.track.divergence import backproject_mask
from mlrecon.track.frame_check import blank_color

CHROMA_BINS = 32
BRIGHT_BINS = 8


def color_features(rgb: np.ndarray) -> np.ndarray:
    """Histogram bin of every pixel in the normalised colour space.

    Parameters
    ----------
    rgb : ndarray
        (..., 3) uint8.

    Returns
    -------
    ndarray
        (...,) int64 bin index in ``[0, CHROMA_BINS**2 * BRIGHT_BINS)``.
    """
    c = rgb.astype(np.int32)
    s = c[..., 0] + c[..., 1] + c[..., 2] + 3
    r = (c[..., 0] + 1) * CHROMA_BINS // s
    g = (c[..., 1] + 1) * CHROMA_BINS // s
    b = np.minimum((s - 3) * BRIGHT_BINS // 766, BRIGHT_BINS - 1)
    return ((r * CHROMA_BINS + g) * BRIGHT_BINS + b).astype(np.int64)


def histogram(bins: np.ndarray, smooth: float = 1.0) -> np.ndarray:
    """Normalised, smoothed histogram (CHROMA_BINS, CHROMA_BINS, BRIGHT_BINS) of bin indices (N,)."""
    h = np.bincount(bins.ravel(), minlength=CHROMA_BINS * CHROMA_BINS * BRIGHT_BINS).astype(np.float64)
    h = h.reshape(CHROMA_BINS, CHROMA_BINS, BRIGHT_BINS)
    if smooth > 0:
        h = ndimage.gaussian_filter(h, (smooth, smooth, smooth), mode="constant")
    h += 1e-6 * max(float(h.sum()), 1.0) / h.size
    return h / h.sum()


def fit_plane_ransac(
    points: np.ndarray, rng: np.random.Generator, iters: int = 60, tol: float = 0.005
) -> tuple[np.ndarray, float] | None:
    """Dominant plane ``n . x = d`` of (N, 3) points (RANSAC, then least squares on the inliers).

    Returns ``(n, d)`` with ``n`` a unit normal pointing towards the camera (``d < 0`` side is the camera's),
    or None with fewer than 3 points.
    """
    if len(points) < 3:
        return None
    best_n, best_d, best_count = None, 0.0, -1
    idx = rng.integers(0, len(points), size=(iters, 3))
    for i0, i1, i2 in idx:
        a, b, c = points[i0], points[i1], points[i2]
        n = np.cross(b - a, c - a)
        nn = float(np.linalg.norm(n))
        if nn < 1e-12:
            continue
        n /= nn
        d = float(n @ a)
        count = int(np.sum(np.abs(points @ n - d) < tol))
        if count > best_count:
            best_n, best_d, best_count = n, d, count
    if best_n is None:
        return None
    inl = points[np.abs(points @ best_n - best_d) < tol]
    if len(inl) >= 3:
        mu = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - mu, full_matrices=False)
        best_n = vt[2]
        best_d = float(best_n @ mu)
    if best_d > 0:  # orient the normal towards the camera (origin): n . 0 - d > 0
        best_n, best_d = -best_n, -best_d
    return best_n, best_d


@dataclasses.dataclass
class SegmentParams:
    """Segmentation settings.

    Attributes
    ----------
    prior : float
        Prior probability of a pixel being probe, for the colour posterior.
    threshold : float
        A pixel is probe-coloured where the posterior exceeds this.
    bg_learning_rate : float
        How fast the background histogram follows the live frames (per frame, 0-1).
    min_height_m : float
        A probe pixel stands this far (m) above the depth's dominant plane (the table).
    d_min, d_max : float
        Valid depth range (m); outside it a pixel has no depth.
    use_depth : bool
        Gate the colour by the height test (and grow into depth holes); False: colour alone.
    min_area_px : int
        The largest component must have at least this many pixels (at the working resolution), and
        without the growth so must every other piece kept.
    open_iterations : int
        Binary opening before the components are labelled (removes speckle).
    grow_px : int
        Geodesic dilation (pixels) of the kept pieces into probe-coloured pixels that pass the height
        test or have no depth; 0 = off.
    object_size_m : float
        The probe's size (m, its bounding-box diagonal): pieces whose centroid lies within its projected
        size of the largest component's are the same probe (split by the hand); 0 = the largest only.
    object_dims_m : tuple of float, optional
        The probe's bounding-box dimensions (m, any order). The pieces kept must fit the probe together:
        their 3D points' two largest extents along their principal axes at most the probe's bounding-box
        diagonal and the diagonal of its two smaller sides, plus ``fit_margin_m`` (a probe-coloured
        surface beside the probe, phantom B's front face below a hand-covered probe, spreads the pieces
        across); None = no such test.
    fit_margin_m : float
        Margin of that test for depth noise and edge pixels (m).
    follow_px : int
        Without a tracked pose's box, the piece with most pixels within this many pixels of the last
        mask is the probe rather than the largest (0 = the largest), if it has at least
        ``follow_min_fraction`` of the largest piece's pixels.
    """

    prior: float = 0.1
    threshold: float = 0.5
    bg_learning_rate: float = 0.2
    min_height_m: float = 0.008
    d_min: float = 0.1
    d_max: float = 2.0
    use_depth: bool = True
    min_area_px: int = 30
    open_iterations: int = 1
    grow_px: int = 8
    object_size_m: float = 0.0
    object_dims_m: tuple[float, float, float] | None = None
    fit_margin_m: float = 0.01
    follow_px: int = 8
    follow_min_fraction: float = 0.5


def _extents(points: np.ndarray) -> np.ndarray:
    """(2,) the two largest robust extents (2nd to 98th percentile, m) of (N, 3) points along their
    principal axes."""
    c = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    q = c @ vt[:2].T
    lo, hi = np.percentile(q, [2, 98], axis=0)
    return np.asarray(hi - lo)


def _fitting_pieces(
    lab: np.ndarray,
    anchor: int,
    keep: list[int],
    sizes: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    dims_m: tuple[float, float, float],
    margin_m: float = 0.01,
    d_range: tuple[float, float] = (0.1, 2.0),
    max_points: int = 300,
) -> list[int]:
    """The pieces of ``keep`` (labels in ``lab``) that fit one probe with the ``anchor`` piece: added
    largest first while the 3D points of all the pieces taken so far have their two largest extents
    (:func:`_extents`) within the probe's bounding-box diagonal and the diagonal of its two smaller sides
    (``dims_m``) plus ``margin_m``; the points are the pieces' pixels with depth in ``d_range`` (m), at
    most ``max_points`` of each."""
    d = np.sort(np.asarray(dims_m, float))
    limit = np.array([np.linalg.norm(d), np.hypot(d[0], d[1])]) + margin_m
    rng = np.random.default_rng(0)

    def points(i: int) -> np.ndarray:
        p = backproject_mask(lab == i, depth, K, d_range[0], d_range[1]).astype(np.float64)
        if len(p) > max_points:
            p = p[rng.choice(len(p), max_points, replace=False)]
        return np.asarray(p)

    taken = [anchor]
    pts = points(anchor)
    for i in sorted((k for k in keep if k != anchor), key=lambda k: -sizes[k - 1]):
        p = points(i)
        both = np.concatenate([pts, p])
        if len(both) >= 3 and np.all(_extents(both) <= limit):
            taken.append(i)
            pts = both
    return taken


class ReferenceAppearance:
    """The probe's appearance learnt from reference images; segments live frames (see the module doc).

    Parameters
    ----------
    references : list of (ndarray, ndarray)
        K pairs of (H, W, 3) uint8 RGB reference image and (H, W) mask (non-zero = probe).
    params : SegmentParams, optional
    seed : int
        Seed of the plane fit's sampling.
    """

    def __init__(
        self,
        references: list[tuple[np.ndarray, np.ndarray]],
        params: SegmentParams | None = None,
        seed: int = 0,
    ) -> None:
        if not references:
            raise ValueError("at least one reference image with a mask is needed")
        fg = [color_features(img[np.asarray(m) != 0]) for img, m in references]
        allfg = np.concatenate(fg)
        if allfg.size == 0:
            raise ValueError("the reference masks are empty")
        self.h_fg = histogram(allfg).ravel()
        self.h_bg: np.ndarray | None = None
        self.p = params or SegmentParams()
        self.rng = np.random.default_rng(seed)
        self.last_mask: np.ndarray | None = None

    def probability(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) float posterior of the probe per pixel (the background model must exist)."""
        b = color_features(rgb)
        assert self.h_bg is not None
        f = self.p.prior * self.h_fg[b]
        g = (1.0 - self.p.prior) * self.h_bg[b]
        return np.asarray(f / (f + g))

    def _update_background(self, rgb: np.ndarray, exclude: np.ndarray | None) -> None:
        px = rgb if exclude is None else rgb[~exclude]
        h = histogram(color_features(px)).ravel()
        rate = 1.0 if self.h_bg is None else self.p.bg_learning_rate
        self.h_bg = h if self.h_bg is None else (1 - rate) * self.h_bg + rate * h

    def height_mask(self, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(H, W) bool: valid depth in range standing above the scene's dominant plane by min_height_m."""
        H, W = depth.shape
        valid = (depth >= self.p.d_min) & (depth <= self.p.d_max)
        vs, us = np.nonzero(valid[::4, ::4])
        z = depth[::4, ::4][vs, us].astype(np.float64)
        P = np.column_stack([(us * 4 - K[0, 2]) / K[0, 0] * z, (vs * 4 - K[1, 2]) / K[1, 1] * z, z])
        plane = fit_plane_ransac(P, self.rng)
        if plane is None:
            return valid
        n, d = plane
        vv, uu = np.mgrid[0:H, 0:W]
        zf = depth.astype(np.float64)
        h = ((uu - K[0, 2]) / K[0, 0] * zf) * n[0] + ((vv - K[1, 2]) / K[1, 1] * zf) * n[1] + zf * n[2] - d
        return valid & (h > self.p.min_height_m)

    def segment(
        self,
        rgb: np.ndarray,
        depth: np.ndarray | None,
        K: np.ndarray | None,
        anchor_box: np.ndarray | None = None,
    ) -> np.ndarray:
        """Segment the probe in one frame.

        Parameters
        ----------
        rgb : ndarray
            (H, W, 3) uint8.
        depth : ndarray or None
            (H, W) metres (0 = no data); None skips the depth cue.
        K : ndarray or None
            (3, 3) intrinsics (needed for the depth cue).
        anchor_box : ndarray, optional
            (4,) image box (x0, y0, x1, y1) in pixels where the probe is expected (the tracked pose's
            projected box): the component with the most pixels in it, rather than the largest, is the
            probe, where any has pixels in it.

        Returns
        -------
        ndarray
            (H, W) bool mask (empty on a blank frame, see :func:`~mlrecon.track.frame_check.blank_color`).
        """
        if blank_color(rgb):
            # a blank frame (camera fault) shows no probe and must not teach the background model
            return np.zeros(rgb.shape[:2], bool)
        if self.h_bg is None:
            # first frame: a background model from the whole frame, then one from outside a first mask
            self._update_background(rgb, None)
            first = self._segment(rgb, depth, K, anchor_box)
            self.h_bg = None
            self._update_background(
                rgb, ndimage.binary_dilation(first, iterations=4) if first.any() else None
            )
        m = self._segment(rgb, depth, K, anchor_box)
        self._update_background(rgb, ndimage.binary_dilation(m, iterations=4) if m.any() else None)
        self.last_mask = m
        return m

    def _segment(
        self,
        rgb: np.ndarray,
        depth: np.ndarray | None,
        K: np.ndarray | None,
        anchor_box: np.ndarray | None = None,
    ) -> np.ndarray:
        colour = self.probability(rgb) > self.p.threshold
        grow = colour
        m = colour
        if self.p.use_depth and depth is not None and K is not None:
            d = np.asarray(depth)
            m = colour & self.height_mask(d, K)
            # Probe-coloured pixels without depth (projector shadow, grazing angles on the probe's sides)
            # may join the depth-supported mask they touch; nothing else may.
            grow = m | (colour & ~((d >= self.p.d_min) & (d <= self.p.d_max)))
        if self.p.open_iterations:
            m = ndimage.binary_opening(m, iterations=self.p.open_iterations)
        lab, n = ndimage.label(m)
        if n == 0:
            return np.zeros_like(m)
        sizes = np.bincount(lab.ravel())[1:]
        big = int(np.argmax(sizes)) + 1
        # where the probe is expected, if anywhere: the tracked pose's projected box, else the last mask
        # (the probe moves a few pixels between checks); the piece with most pixels there is the probe,
        # however large a probe-coloured surface elsewhere is (phantom B's dark front face outsized the
        # probe under the hand, and the detector then took the face's centroid for the probe's)
        expect, least = None, self.p.min_area_px
        if anchor_box is not None:
            x0, y0, x1, y1 = np.asarray(anchor_box, float)
            expect = np.zeros(m.shape, bool)
            expect[int(max(y0, 0)) : int(y1) + 1, int(max(x0, 0)) : int(x1) + 1] = True
        elif self.p.follow_px and self.last_mask is not None and self.last_mask.shape == m.shape:
            expect = ndimage.binary_dilation(self.last_mask, iterations=self.p.follow_px)
            # unconfirmed by a pose, the last mask may have been the wrong surface: a piece much larger
            # than the one it leads to takes over
            least = max(least, int(self.p.follow_min_fraction * sizes[big - 1]))
        if expect is not None:
            inside = np.bincount(lab[expect], minlength=n + 1)[1:]
            ok = np.nonzero((inside > 0) & (sizes >= least))[0]
            if ok.size:
                big = int(ok[np.argmax(inside[ok])]) + 1
        if sizes[big - 1] < self.p.min_area_px:
            return np.zeros_like(m)
        # keep the largest component and the pieces close enough to be the same probe (split by the
        # hand, any size: the growth below joins them): centroid within the object's projected size of
        # the largest one's
        keep = [big]
        if K is not None and self.p.object_size_m > 0 and depth is not None:
            idx = np.arange(1, n + 1)
            cen = np.array(ndimage.center_of_mass(m, lab, idx)).reshape(-1, 2)
            zb = np.asarray(depth)[lab == big]
            zb = zb[zb > 0]
            z = float(np.median(zb)) if zb.size else 1.0
            r_px = K[0, 0] * self.p.object_size_m / max(z, 1e-3)
            close = np.linalg.norm(cen - cen[big - 1], axis=1) <= r_px
            min_piece = 1 if self.p.grow_px else self.p.min_area_px
            keep = list(idx[close & (sizes >= min_piece)])
            if self.p.object_dims_m is not None:
                keep = _fitting_pieces(
                    lab,
                    big,
                    keep,
                    sizes,
                    np.asarray(depth),
                    K,
                    self.p.object_dims_m,
                    self.p.fit_margin_m,
                    (self.p.d_min, self.p.d_max),
                )
        m = np.isin(lab, keep)
        if self.p.grow_px:
            # geodesic dilation within `grow`, of the kept components only: restores the edges the
            # opening took from them and adds the adjacent depth holes. The choice comes first because
            # grown, phantom B's dark side face (speckles after the opening, filled in) outsized the
            # hand-covered probe beside it.
            m = ndimage.binary_dilation(m, iterations=self.p.grow_px, mask=grow)
        m = ndimage.binary_fill_holes(m)
        return np.asarray(m, bool)
