"""Reconstruction metrics of a compounded volume against truth labels (the paper's protocol).

Protocol (documented in docs/compounding.md):

1. The truth label volume (simulator: phantom frame, labels 0..5) is resampled into the compounded volume's
   grid by nearest neighbour through ``T_vol_labels`` (for a simulated recording ``T_C_Phantom`` from
   /truth/phantom_pose), so both live voxel for voxel in one grid. Only voxels the reconstruction covers
   take part: pixel hits (non-zero coverage) and hole-filled voxels within 2 voxels of a hit (the gaps
   between frames; the fill reaches further out beyond the sweep, where it only extrapolates), or without a
   coverage volume every non-zero voxel; cracks of ``2 * close_vox`` voxels closed.
2. Each connected component (26-connectivity) of a truth structure class (lesion, vessel) is segmented in
   its neighbourhood of the smoothed compounded volume. The smoothing (Gaussian, ``sigma_vox``) is a
   normalised convolution over the voxels with data, so the uncovered zeros beyond the edge of the
   reconstruction (the bottom of the frames, the sides and ends of a sweep) do not darken the voxels near
   it, which made a plain Gaussian's threshold leak into that band. The polarity (darker or brighter than
   the tissue; lesions may be either) and the threshold (halfway between the median intensity inside the
   structure and the median of all covered tissue) come from the smoothed values. Only lesions the
   reconstruction covers for at least ``min_covered`` (90 %) of their voxels count; vessels run through
   the whole phantom, so their covered part is evaluated.
3. The truth component is matched with the thresholded connected component overlapping it most.
4. Per matched structure: Dice, Hausdorff distance (max and 95th percentile of the symmetric surface
   distances), average symmetric surface distance, and the size error along the truth component's principal
   axes (extent of each mask projected on the axes, estimate minus truth). Distances in mm.
5. Without segmentation (:func:`evaluate_label_volumes`): the truth label slices compounded with the
   estimated poses and with the true poses (:mod:`mlrecon.compound.labels`) are compared structure by
   structure, each structure the connected component of the class overlapping the truth component most
   within ``margin_vox`` of it; this isolates the pose error from the segmentation.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from mlrecon.errors import UserError
from mlrecon.runtime.messages import Volume

STRUCTURES = {2: "lesion", 3: "vessel"}
TISSUE = 1
_CONN = np.ones((3, 3, 3), bool)
_PAD = 8  # box margin around a structure, voxels: more than segment_component's margin_vox (6)


def voxel_to_world(vol: Volume) -> np.ndarray:
    """(4, 4) matrix from voxel index (x, y, z, 1) to the volume's frame, metres."""
    M = np.eye(4)
    M[:3, :3] = np.asarray(vol.direction, float) @ np.diag(np.asarray(vol.spacing, float))
    M[:3, 3] = np.asarray(vol.origin, float)
    return M


def resample_labels(labels: Volume, target: Volume, T_target_labels: np.ndarray) -> np.ndarray:
    """Nearest-neighbour resampling of ``labels`` into ``target``'s grid.

    Parameters
    ----------
    labels : Volume
        Label volume (uint8) in its own frame.
    target : Volume
        Grid to resample into.
    T_target_labels : ndarray
        (4, 4) maps points of the labels' frame to the target's frame, metres.

    Returns
    -------
    ndarray
        (Z, Y, X) uint8 labels on the target grid (0 outside the label volume).
    """
    return resample_volume(
        Volume(np.asarray(labels.data, np.uint8), labels.spacing, labels.origin, labels.direction),
        target,
        T_target_labels,
    )


def otsu_threshold(values: np.ndarray) -> float:
    """Otsu's threshold of a 1-D sample (256-bin histogram over its range)."""
    v = np.asarray(values, float)
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        return lo
    hist, edges = np.histogram(v, bins=256, range=(lo, hi))
    centres = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mu0 = m0 / np.maximum(w0, 1)
    mu1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    return float(centres[int(np.argmax(between))])


def _surface(mask: np.ndarray) -> np.ndarray:
    return mask & ~ndimage.binary_erosion(mask, structure=_CONN, border_value=0)


def surface_distances(a: np.ndarray, b: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Symmetric surface distances between masks ``a`` and ``b`` (concatenated a->b and b->a), same units
    as ``spacing`` ((3,) along x, y, z)."""
    samp = tuple(float(s) for s in np.asarray(spacing)[::-1])  # (z, y, x)
    sa, sb = _surface(a), _surface(b)
    if not sa.any() or not sb.any():
        return np.array([np.inf])
    da = ndimage.distance_transform_edt(~sb, sampling=samp)[sa]
    db = ndimage.distance_transform_edt(~sa, sampling=samp)[sb]
    return np.concatenate([da, db])


def principal_extents(mask: np.ndarray, axes: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Extent of ``mask`` along each of the (3, 3) unit ``axes`` (rows, in x/y/z voxel-space metres)."""
    z, y, x = np.nonzero(mask)
    if x.size == 0:
        return np.zeros(3)
    pts = np.stack([x, y, z], axis=1) * np.asarray(spacing)[None, :]
    proj = pts @ axes.T
    return proj.max(axis=0) - proj.min(axis=0) + np.abs(axes) @ np.asarray(spacing)


@dataclasses.dataclass
class StructureMetrics:
    name: str
    component: int
    dice: float
    hausdorff_mm: float
    hausdorff95_mm: float
    asd_mm: float
    size_true_mm: list[float]
    size_error_mm: list[float]
    voxels_true: int
    voxels_est: int

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def segment_component(
    smooth: np.ndarray,
    truth_comp: np.ndarray,
    tissue: np.ndarray,
    covered: np.ndarray,
    margin_vox: int = 6,
    method: str = "midpoint",
    tissue_level: float | None = None,
    edge_vox: int = 0,
) -> np.ndarray:
    """Segment one structure near its truth component (module docstring, step 2).

    The polarity (darker or brighter than the tissue around it) and the threshold are computed from the
    smoothed volume in the component's neighbourhood (dilated by ``margin_vox``): ``"midpoint"`` halfway
    between the median inside the truth component and the median of the tissue ring around it (unbiased
    under symmetric blur), ``"otsu"`` Otsu's threshold of the neighbourhood. The result is the thresholded
    connected component overlapping the truth most, as a (Z, Y, X) bool mask.
    """
    near = ndimage.binary_dilation(truth_comp, structure=_CONN, iterations=margin_vox) & covered
    ring = near & tissue & ~truth_comp
    inside = truth_comp & covered
    if not ring.any() or not inside.any():
        return np.zeros_like(truth_comp)
    m_in = float(np.median(smooth[inside]))
    m_ring = float(np.median(smooth[ring])) if tissue_level is None else tissue_level
    thr = 0.5 * (m_in + m_ring) if method == "midpoint" else otsu_threshold(smooth[near & (inside | ring)])
    darker = m_in < m_ring
    # Keep off the edge of the reconstruction (the dark bottom of the frames, the sweep's ends).
    interior = (
        ndimage.binary_erosion(covered, structure=_CONN, iterations=edge_vox) if edge_vox > 0 else covered
    )
    seg = ((smooth < thr) if darker else (smooth > thr)) & near & interior
    return _best_component(seg, truth_comp)


def compare_masks(
    name: str, comp: int, est: np.ndarray, ref: np.ndarray, spacing_mm: np.ndarray
) -> StructureMetrics:
    """Metrics of mask ``est`` against mask ``ref`` (same grid; ``spacing_mm`` (3,) along x, y, z)."""
    inter = np.count_nonzero(est & ref)
    dice = 2.0 * inter / float(max(1, int(np.count_nonzero(est)) + int(np.count_nonzero(ref))))
    d = surface_distances(ref, est, spacing_mm)
    z, y, x = np.nonzero(ref)
    pts = np.stack([x, y, z], axis=1) * spacing_mm[None, :]
    _, vecs = np.linalg.eigh(np.cov(pts.T))
    axes = vecs.T[::-1]  # major axis first
    st = principal_extents(ref, axes, spacing_mm)
    se = principal_extents(est, axes, spacing_mm) - st if est.any() else -st
    return StructureMetrics(
        name=name,
        component=comp,
        dice=float(dice),
        hausdorff_mm=float(np.max(d)),
        hausdorff95_mm=float(np.percentile(d, 95)),
        asd_mm=float(np.mean(d)),
        size_true_mm=[float(v) for v in st],
        size_error_mm=[float(v) for v in se],
        voxels_true=int(ref.sum()),
        voxels_est=int(est.sum()),
    )


def resample_volume(src: Volume, target: Volume, T_target_src: np.ndarray | None = None) -> np.ndarray:
    """Nearest-neighbour resampling of ``src``'s data onto ``target``'s grid (0 outside), src dtype."""
    T = np.eye(4) if T_target_src is None else T_target_src
    nz, ny, nx = target.data.shape
    M = np.linalg.inv(voxel_to_world(src)) @ np.linalg.inv(T) @ voxel_to_world(target)
    out = np.zeros((nz, ny, nx), src.data.dtype)
    lz, ly, lx = src.data.shape
    yy, xx = np.meshgrid(np.arange(ny, dtype=float), np.arange(nx, dtype=float), indexing="ij")
    for z in range(nz):
        p = (
            M[:3, 0, None, None] * xx
            + M[:3, 1, None, None] * yy
            + M[:3, 2, None, None] * z
            + M[:3, 3, None, None]
        )
        q = np.floor(p + 0.5).astype(np.int64)
        ok = (q[0] >= 0) & (q[0] < lx) & (q[1] >= 0) & (q[1] < ly) & (q[2] >= 0) & (q[2] < lz)
        out[z][ok] = src.data[q[2][ok], q[1][ok], q[0][ok]]
    return out


def _components(
    truth_labels: np.ndarray, cls: int, pad: int
) -> list[tuple[int, tuple[slice, ...], np.ndarray]]:
    """Connected components of class ``cls``: (component id, bounding box grown by ``pad`` voxels, the
    component's mask inside that box). All per-structure work runs in the box (same result, far faster)."""
    tl, _ = ndimage.label(truth_labels == cls, structure=_CONN)
    out = []
    for comp, box in enumerate(ndimage.find_objects(tl), start=1):
        if box is None:
            continue
        sl = tuple(
            slice(max(0, b.start - pad), min(n, b.stop + pad))
            for b, n in zip(box, truth_labels.shape, strict=True)
        )
        out.append((comp, sl, tl[sl] == comp))
    return out


def masked_smooth(
    values: np.ndarray, covered: np.ndarray, sigma_vox: float, where: np.ndarray | None = None
) -> np.ndarray:
    """Gaussian smoothing of ``values`` over the ``covered`` voxels only (normalised convolution).

    ``G * (v c) / G * c`` with ``c`` the covered mask: near the edge of the reconstruction (the bottom of
    the frames, the ends and sides of a sweep) the uncovered zeros do not darken the result, which a plain
    Gaussian would do by up to half the tissue level there.

    Parameters
    ----------
    values : ndarray
        (Z, Y, X) volume.
    covered : ndarray
        (Z, Y, X) bool, voxels that carry data (hit or hole-filled).
    sigma_vox : float
        Gaussian standard deviation, voxels.
    where : ndarray, optional
        (Z, Y, X) bool, voxels to return a value for (default ``covered``); a voxel there without covered
        voxels within a few sigma gets 0.

    Returns
    -------
    ndarray
        (Z, Y, X) float64, 0 outside ``where``.
    """
    where = covered if where is None else where
    c = covered.astype(np.float64)
    num = ndimage.gaussian_filter(np.where(covered, values, 0).astype(np.float64), sigma_vox)
    den = ndimage.gaussian_filter(c, sigma_vox)
    out = np.zeros(values.shape, np.float64)
    np.divide(num, den, out=out, where=where & (den > 1e-6))
    return out


class _Prepared:
    """A volume's covered region, smoothed values and tissue level (module docstring, steps 1-2)."""

    def __init__(
        self,
        values: np.ndarray,
        coverage: np.ndarray | None,
        truth: np.ndarray,
        sigma_vox: float,
        close_vox: int,
        reach_vox: int = 2,
    ) -> None:
        data = values > 0
        if coverage is not None:
            hit = coverage > 0
            # hole-filled voxels count only near a pixel hit: further out they are extrapolations (the
            # fill reaches 9 voxels beyond the sides and bottom of the sweep)
            near_hit = ndimage.binary_dilation(hit, structure=_CONN, iterations=reach_vox)
            data = (data & near_hit) | hit
        self.covered = ndimage.binary_closing(data, structure=_CONN, iterations=close_vox) | data
        # Smoothed over the voxels with data only, so the edge of the reconstruction does not darken it.
        self.smooth = masked_smooth(values, data, sigma_vox, where=self.covered)
        self.tissue = (truth == TISSUE) & self.covered
        # The tissue level is the median over all covered tissue: a local ring would include the acoustic
        # shadow behind a lesion and let the segmentation leak into it.
        self.level = float(np.median(self.smooth[self.tissue])) if self.tissue.any() else None

    def segment(self, t: np.ndarray, sl: tuple[slice, ...]) -> np.ndarray:
        """Segmentation of truth component ``t`` given inside the box ``sl`` (same shape as ``t``)."""
        return segment_component(
            self.smooth[sl], t, self.tissue[sl], self.covered[sl], tissue_level=self.level
        )


def evaluate(
    volume: Volume,
    truth_labels: np.ndarray,
    *,
    coverage: np.ndarray | None = None,
    reference: np.ndarray | None = None,
    reference_coverage: np.ndarray | None = None,
    sigma_vox: float = 2.0,
    min_voxels: int = 20,
    close_vox: int = 1,
    min_covered: float = 0.9,
) -> list[StructureMetrics]:
    """Per-structure metrics of ``volume`` against labels already on its grid (:func:`resample_labels`).

    With ``reference`` (a volume compounded with true poses, resampled onto this grid with
    :func:`resample_volume`), each structure's segmentation is compared with the reference's segmentation of
    the same structure instead of with the truth labels (the paper's estimated-vs-true-pose protocol); a
    structure then counts only where both volumes cover it.
    """
    values = np.asarray(volume.data)
    if truth_labels.shape != values.shape:
        raise UserError(
            f"truth labels of shape {truth_labels.shape} do not match the volume's {values.shape}"
        )
    spacing_mm = np.asarray(volume.spacing, float) * 1e3
    est = _Prepared(values, coverage, truth_labels, sigma_vox, close_vox)
    ref = (
        None
        if reference is None
        else _Prepared(np.asarray(reference), reference_coverage, truth_labels, sigma_vox, close_vox)
    )
    covered = est.covered if ref is None else est.covered & ref.covered
    out: list[StructureMetrics] = []
    for cls, name in STRUCTURES.items():
        # Components of the whole structure; only those the sweep covers (almost) entirely are evaluated,
        # a structure cut by the edge of the scanned region has no reconstructable boundary there.
        for comp, sl, whole in _components(truth_labels, cls, _PAD):
            t = whole & covered[sl]
            need = min_covered if cls != 3 else 0.0  # vessels: the covered part
            if t.sum() < min_voxels or t.sum() < need * whole.sum():
                continue
            p = est.segment(t, sl)
            target = t if ref is None else ref.segment(t, sl)
            if not target.any():
                continue
            out.append(compare_masks(name, comp, p, target, spacing_mm))
    return out


def _best_component(mask: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The connected component of ``mask`` overlapping ``target`` most (empty if none overlaps)."""
    lab, _ = ndimage.label(mask, structure=_CONN)
    hit = lab[target & mask]
    if hit.size == 0:
        return np.zeros_like(mask)
    return lab == np.bincount(hit).argmax()


def evaluate_label_volumes(
    masks: dict[int, np.ndarray],
    covered: np.ndarray,
    truth_labels: np.ndarray,
    spacing_m: np.ndarray,
    *,
    reference: dict[int, np.ndarray] | None = None,
    reference_covered: np.ndarray | None = None,
    min_voxels: int = 20,
    min_covered: float = 0.9,
    margin_vox: int = 6,
) -> list[StructureMetrics]:
    """Per-structure metrics of compounded label volumes (no segmentation; module docstring, step 5).

    Parameters
    ----------
    masks : dict
        Class label -> (Z, Y, X) bool mask compounded from the truth label slices
        (:func:`mlrecon.compound.labels.compound_labels`), e.g. with the estimated poses.
    covered : ndarray
        (Z, Y, X) bool, voxels those masks cover.
    truth_labels : ndarray
        (Z, Y, X) truth label volume on the same grid (:func:`resample_labels`); its connected
        components name the structures and select them (lesions covered for ``min_covered``).
    spacing_m : ndarray
        (3,) voxel size along x, y, z, metres.
    reference : dict, optional
        Masks of the same classes compounded with the true poses: each structure is compared with the
        reference's instead of with the truth component (the pose error alone).
    reference_covered : ndarray, optional
        (Z, Y, X) bool coverage of ``reference``.

    Returns
    -------
    list of StructureMetrics
    """
    spacing_mm = np.asarray(spacing_m, float) * 1e3
    both = covered if reference_covered is None else covered & reference_covered
    out: list[StructureMetrics] = []
    for cls, name in STRUCTURES.items():
        if cls not in masks or (reference is not None and cls not in reference):
            continue
        for comp, sl, whole in _components(truth_labels, cls, margin_vox + 2):
            t = whole & both[sl]
            need = min_covered if cls != 3 else 0.0
            if t.sum() < min_voxels or t.sum() < need * whole.sum():
                continue
            near = ndimage.binary_dilation(t, structure=_CONN, iterations=margin_vox) & both[sl]
            est = _best_component(masks[cls][sl] & near, t)
            target = t if reference is None else _best_component(reference[cls][sl] & near, t)
            if not target.any():
                continue
            out.append(compare_masks(name, comp, est, target, spacing_mm))
    return out


def register_rigid(
    moving: Volume,
    fixed: Volume,
    *,
    moving_coverage: np.ndarray | None = None,
    fixed_coverage: np.ndarray | None = None,
    sigma_vox: float = 1.5,
    n_samples: int = 20000,
    seed: int = 0,
) -> np.ndarray:
    """Rigid registration of ``moving`` onto ``fixed`` (the "after registration" of the paper's protocol).

    Maximises the normalised cross-correlation of the two volumes, each smoothed over its covered voxels
    (:func:`masked_smooth`), at ``n_samples`` random covered voxels of ``fixed`` (those at least 2 voxels
    inside its coverage), ``moving`` sampled trilinearly where its coverage is; 6 parameters (rotation
    vector about the samples' centroid, translation), Powell's method from the identity.

    Parameters
    ----------
    moving, fixed : Volume
        Volumes in one frame (e.g. both in the camera frame), any grids.
    moving_coverage, fixed_coverage : ndarray, optional
        (Z, Y, X) hit counts; voxels with a non-zero value count as covered anyway.
    sigma_vox : float
        Smoothing before matching, voxels of each volume.
    n_samples : int
        Voxels of ``fixed`` the similarity is computed on.
    seed : int
        Seeds the sample.

    Returns
    -------
    ndarray
        (4, 4) ``T_fixed_moving``: maps points of ``moving``'s frame to where they belong in ``fixed``'s
        (identity if there is not enough overlap to register).
    """
    from scipy import optimize

    from mlrecon.geometry.transforms import make_T, so3_exp

    def prep(v: Volume, cov: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(v.data) > 0
        if cov is not None:
            c |= np.asarray(cov) > 0
        return masked_smooth(np.asarray(v.data), c, sigma_vox), c

    sf, cf = prep(fixed, fixed_coverage)
    sm, cm = prep(moving, moving_coverage)
    # NaN outside the moving volume's coverage: a trilinear sample touching it is left out.
    smn = np.where(cm, sm, np.nan).astype(np.float32)
    del sm
    inner = ndimage.binary_erosion(cf, structure=_CONN, iterations=2)
    idx = np.flatnonzero(inner)
    if idx.size < 1000:
        return np.eye(4)
    rng = np.random.default_rng(seed)
    idx = rng.choice(idx, size=min(n_samples, idx.size), replace=False)
    z, y, x = np.unravel_index(idx, sf.shape)
    vf = sf[z, y, x]
    pf = (voxel_to_world(fixed) @ np.stack([x, y, z, np.ones_like(x)]).astype(float))[:3]  # (3, n)
    centre = pf.mean(axis=1, keepdims=True)
    to_moving = np.linalg.inv(voxel_to_world(moving))

    def T_fixed_moving(q: np.ndarray) -> np.ndarray:
        # q: rotation vector (0.01 rad units) about the centroid, translation (mm)
        R = so3_exp(np.asarray(q[:3], float) * 0.01)
        t = np.asarray(q[3:], float) * 1e-3
        return make_T(R, (centre[:, 0] - R @ centre[:, 0]) + t)

    def cost(q: np.ndarray) -> float:
        T_mf = np.linalg.inv(T_fixed_moving(q))  # fixed-frame sample -> moving frame
        pm = to_moving @ (T_mf @ np.vstack([pf, np.ones((1, pf.shape[1]))]))
        coords = pm[2::-1]  # (z, y, x) voxel coordinates
        vm = ndimage.map_coordinates(smn, coords, order=1, cval=np.nan)
        w = np.isfinite(vm)
        if w.sum() < 0.2 * vf.size:
            return 1.0
        vm = vm[w]
        a, b = vf[w] - vf[w].mean(), vm - vm.mean()
        den = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
        return 1.0 - float(np.sum(a * b)) / den if den > 0 else 1.0

    res = optimize.minimize(
        cost, np.zeros(6), method="Powell", options={"xtol": 1e-2, "ftol": 1e-6, "maxfev": 800}
    )
    if not np.isfinite(res.fun) or res.fun >= cost(np.zeros(6)):
        return np.eye(4)
    return T_fixed_moving(res.x)


def labels_path_for(recording: str | Path) -> Path:
    """The simulator's truth label volume beside ``recording``: ``rec.mcap`` -> ``rec.labels.nrrd``."""
    p = Path(recording)
    return p.with_name(p.name.split(".")[0] + ".labels.nrrd")


def evaluate_simulated(
    volume: Volume, recording: str | Path, coverage: np.ndarray | None = None
) -> list[StructureMetrics] | None:
    """Metrics of ``volume`` (camera frame) against a simulated recording's truth, or None without truth.

    Reads ``rec.labels.nrrd`` beside the recording and the first valid /truth/phantom_pose; returns None when
    either is absent (a real recording), so ``mlrecon run`` can call it on any input.
    """
    from mlrecon.io.mcap_io import read
    from mlrecon.io.volume_io import read_volume

    lp = labels_path_for(recording)
    if not lp.is_file():
        return None
    T = None
    for _, _, msg in read(recording, ["/truth/phantom_pose"]):
        if getattr(msg, "valid", False):
            T = np.asarray(msg.T, float)
            break
    if T is None:
        return None
    truth = resample_labels(read_volume(lp), volume, T)
    return evaluate(volume, truth, coverage=coverage)
