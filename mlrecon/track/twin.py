"""Tell a pose from its near-symmetric twin by the pixels where the two differ.

Every linear probe is nearly symmetric under a turn of 180 degrees about its long axis (z of {P}); only
small parts (an orientation ridge or notch, a coloured marker, the cable exit) differ. A whole-image score
(IoU, depth agreement) then rates a pose and its twin within a percent of each other, and noise decides.
:func:`twin_costs` looks only at the pixels where the two renderings differ (silhouette, depth or colour)
and compares each rendering with the observation there, so the asymmetric parts decide.
"""

from __future__ import annotations

import hashlib

import numpy as np

from mlrecon.geometry.transforms import pose_difference
from mlrecon.render.mesh import Mesh, sample_surface
from mlrecon.render.rasterizer import RenderResult, render


def _match_costs(
    r: RenderResult,
    v: np.ndarray,
    u: np.ndarray,
    depth: np.ndarray,
    color: np.ndarray | None,
    gain: float,
    trunc_m: float,
    trunc_rgb: float,
    tolerance_px: int,
) -> np.ndarray:
    """(N,) cost in [0, 1] of the observation near pixels (v, u) (N,) against rendering ``r`` there: the
    truncated depth error averaged with the truncated colour error (where colour is given), the best over
    the observed pixels within ``tolerance_px`` (a small misalignment of the pose must not decide)."""
    H, W = depth.shape
    ren_z = r.depth[v, u].astype(np.float64)
    ren_c = gain * r.color[v, u].astype(np.float64)
    best = np.ones(len(v))
    k = int(tolerance_px)
    for dv in range(-k, k + 1):
        for du in range(-k, k + 1):
            vv, uu = np.clip(v + dv, 0, H - 1), np.clip(u + du, 0, W - 1)
            z = depth[vv, uu]
            c = np.where(z > 0, np.minimum(np.abs(ren_z - z), trunc_m) / trunc_m, 1.0)
            if color is not None:
                dc = np.abs(color[vv, uu].astype(np.float64) - ren_c).sum(axis=-1)
                c = 0.5 * c + 0.5 * np.minimum(dc, trunc_rgb) / trunc_rgb
            best = np.minimum(best, c)
    return best


def _mask_costs(
    r: RenderResult,
    mask: np.ndarray,
    depth: np.ndarray,
    color: np.ndarray | None,
    gain: float,
    trunc_m: float,
    trunc_rgb: float,
) -> np.ndarray:
    """(H, W) cost of one rendering by the older rule: 1 where its silhouette and the mask disagree, else
    the truncated depth error (where measured) averaged with the truncated colour error (where given)."""
    cost = np.where(r.mask != mask, 1.0, 0.0)
    dz = np.where(depth > 0, np.minimum(np.abs(r.depth - depth), trunc_m) / trunc_m, 0.0)
    if color is not None:
        dc = np.abs(color.astype(np.float64) - gain * r.color.astype(np.float64)).sum(axis=-1)
        dz = 0.5 * dz + 0.5 * np.minimum(dc, trunc_rgb) / trunc_rgb
    return np.where(r.mask & mask, dz, cost)


def _differing(ra: RenderResult, rb: RenderResult, differ_m: float, differ_rgb: float) -> np.ndarray:
    """(H, W) bool: pixels where two renderings differ (silhouette, depth by ``differ_m``, colour by
    ``differ_rgb``)."""
    differ = ra.mask ^ rb.mask
    both = ra.mask & rb.mask
    dcol = np.abs(ra.color.astype(np.float64) - rb.color.astype(np.float64)).sum(axis=-1)
    return np.asarray(differ | (both & ((np.abs(ra.depth - rb.depth) > differ_m) | (dcol > differ_rgb))))


def _colour_gap(
    r: RenderResult, v: np.ndarray, u: np.ndarray, color: np.ndarray, gain: float, tolerance_px: int
) -> np.ndarray:
    """(N,) smallest colour difference (sum of absolute RGB differences) between rendering ``r`` at pixels
    (v, u) (N,) (times the exposure ``gain``) and the observed colours within ``tolerance_px``."""
    H, W = color.shape[:2]
    ren_c = gain * r.color[v, u].astype(np.float64)
    best = np.full(len(v), np.inf)
    k = int(tolerance_px)
    for dv in range(-k, k + 1):
        for du in range(-k, k + 1):
            vv, uu = np.clip(v + dv, 0, H - 1), np.clip(u + du, 0, W - 1)
            best = np.minimum(best, np.abs(color[vv, uu].astype(np.float64) - ren_c).sum(axis=-1))
    return best


def _exposure_gain(
    ra: RenderResult, rb: RenderResult, differ: np.ndarray, mask: np.ndarray | None, color: np.ndarray | None
) -> float:
    """Observed over rendered brightness on the pixels where both renderings agree and the mask (if given)
    sees the probe: one gain for the exposure (1 without colour or such pixels)."""
    if color is None:
        return 1.0
    seen = ra.mask & rb.mask & ~differ
    if mask is not None:
        seen &= mask
    if not np.any(seen):
        return 1.0
    ren = 0.5 * (ra.color[seen].astype(np.float64) + rb.color[seen])
    return float(color[seen].mean()) / max(float(ren.mean()), 1.0)


def _visible_differing(
    ra: RenderResult,
    rb: RenderResult,
    depth: np.ndarray,
    color: np.ndarray | None,
    mask: np.ndarray | None,
    occlusion_m: float,
    differ_m: float,
    differ_rgb: float,
    tolerance_px: int,
    drop_holes: bool = True,
) -> tuple[np.ndarray, int, float]:
    """The pixels that can tell two renderings apart: (H, W) bool, the number of differing pixels before
    any is left out, and the exposure gain.

    Left out: pixels behind a nearer measurement (by more than ``occlusion_m``: the hand), and, where
    ``color`` is given, pixels without measured depth whose colour matches neither rendering that draws
    them within ``differ_rgb`` (the difference that makes two rendered colours differ; within
    ``tolerance_px``): with no depth nothing says whether such a pixel is the background or an occluder,
    such as the hand's fingers beside the probe in their own depth shadow, and counting them as "the
    probe's part is not there" decided the 180-degree twin wrongly (a development occlusion scan: 44 such
    pixels of 44). ``drop_holes`` False keeps the depth holes (only the hand's pixels are left out)."""
    differ = _differing(ra, rb, differ_m, differ_rgb)
    n_all = int(differ.sum())
    for r in (ra, rb):
        differ &= ~(r.mask & (depth > 0) & (depth < r.depth - occlusion_m))
    gain = _exposure_gain(ra, rb, differ, mask, color)
    if color is not None and drop_holes:
        v, u = np.nonzero(differ & (depth <= 0))
        if len(v):
            fits = np.zeros(len(v), bool)
            for r in (ra, rb):
                fits |= r.mask[v, u] & (_colour_gap(r, v, u, color, gain, tolerance_px) <= differ_rgb)
            differ[v[~fits], u[~fits]] = False
    return differ, n_all, gain


def twin_pixels(
    mesh: Mesh,
    T_a: np.ndarray,
    T_b: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    *,
    color: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    occlusion_m: float = 0.004,
    differ_m: float = 0.002,
    differ_rgb: float = 45.0,
    tolerance_px: int = 1,
) -> tuple[int, int]:
    """How many pixels tell ``T_a`` from ``T_b`` (4, 4): (all where the renderings differ, those of them not
    hidden behind a nearer measurement in ``depth`` (H, W) metres and, with ``color`` (H, W, 3) uint8, not
    on a depth hole whose colour fits neither rendering within ``differ_rgb``; ``mask`` (H, W) bool,
    optional, only sets the exposure gain, as in :func:`twin_costs`). Few of either: from this viewpoint
    the mesh looks the same in both poses (a symmetric mesh); many in all but few visible: the parts that
    tell them apart are hidden (by the hand), and the twin cannot be decided in this frame."""
    H, W = depth.shape
    depth = np.asarray(depth, np.float64)
    ra, rb = render(mesh, T_a, K, W, H), render(mesh, T_b, K, W, H)
    m = None if mask is None else np.asarray(mask) != 0
    differ, n_all, _gain = _visible_differing(
        ra, rb, depth, color, m, occlusion_m, differ_m, differ_rgb, tolerance_px
    )
    return n_all, int(differ.sum())


def twin_costs(
    mesh: Mesh,
    T_a: np.ndarray,
    T_b: np.ndarray,
    mask: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    color: np.ndarray | None = None,
    *,
    occlusion_m: float = 0.004,
    differ_m: float = 0.002,
    differ_rgb: float = 45.0,
    trunc_m: float = 0.01,
    trunc_rgb: float = 120.0,
    use_mask: bool = False,
    tolerance_px: int = 1,
) -> tuple[float, float, int]:
    """Mean costs of poses ``T_a`` and ``T_b`` over the pixels where their renderings differ.

    Parameters
    ----------
    mesh : Mesh
        The model, metres.
    T_a, T_b : ndarray
        (4, 4) T_C_M of the two hypotheses (typically a pose and its 180-degree twin).
    mask : ndarray
        (H, W) bool segmentation.
    depth : ndarray
        (H, W) metres, 0 = no data.
    K : ndarray
        (3, 3) intrinsics.
    color : ndarray or None
        (H, W, 3) uint8 observed colours.
    occlusion_m : float
        A pixel whose measurement is nearer than either rendering by more than this (the hand) is unknown
        and left out; so is, where ``color`` is given, a pixel without measured depth whose colour fits
        neither rendering that draws it within ``differ_rgb`` (an occluder in its depth shadow, or the
        background: nothing tells which).
    differ_m, differ_rgb : float
        Where both renderings cover a pixel, it counts as differing when their depths differ by more than
        ``differ_m`` metres or their colours by more than ``differ_rgb`` (sum of absolute RGB differences).
    trunc_m, trunc_rgb : float
        Truncation of the depth and colour errors.
    use_mask : bool
        Judge silhouettes by the mask (the older rule). By default the measured depth and colour judge
        every differing pixel and the mask only the pixels without depth: a segmenter's mask tends to
        miss exactly the small, differently coloured parts (a red ridge, a marker) that tell the twins
        apart.
    tolerance_px : int
        Each rendered pixel is matched with the best observed pixel within this many pixels.

    Returns
    -------
    cost_a, cost_b : float
        Mean cost in [0, 1] of each hypothesis over the differing pixels (lower is better); 0 and 0 when
        no pixel differs.
    n : int
        Number of differing pixels.
    """
    H, W = mask.shape
    m = np.asarray(mask) != 0
    depth = np.asarray(depth, np.float64)
    ra, rb = render(mesh, T_a, K, W, H), render(mesh, T_b, K, W, H)
    differ, _n_all, gain = _visible_differing(
        ra, rb, depth, color, m, occlusion_m, differ_m, differ_rgb, tolerance_px, drop_holes=not use_mask
    )
    n = int(differ.sum())
    if n == 0:
        return 0.0, 0.0, 0
    if use_mask:
        ca = _mask_costs(ra, m, depth, color, gain, trunc_m, trunc_rgb)[differ].mean()
        cb = _mask_costs(rb, m, depth, color, gain, trunc_m, trunc_rgb)[differ].mean()
        return float(ca), float(cb), n
    # each differing pixel is drawn by one rendering (or both, differently): the observation there matches
    # the one that draws it (cost of a = its mismatch) or not (cost of a = 1 - b's mismatch, where only b
    # draws it); pixels without measured depth and colour fall back to the mask's silhouette
    v, u = np.nonzero(differ)
    ma = _match_costs(ra, v, u, depth, color, gain, trunc_m, trunc_rgb, tolerance_px)
    mb = _match_costs(rb, v, u, depth, color, gain, trunc_m, trunc_rgb, tolerance_px)
    in_a, in_b = ra.mask[v, u], rb.mask[v, u]
    ca = np.where(in_a, ma, 1.0 - mb)
    cb = np.where(in_b, mb, 1.0 - ma)
    if color is None:
        blind = depth[v, u] <= 0
        ca = np.where(blind, (in_a != m[v, u]).astype(float), ca)
        cb = np.where(blind, (in_b != m[v, u]).astype(float), cb)
    return float(ca.mean()), float(cb.mean()), n


FLIP = np.array([[-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""A turn of 180 degrees about the probe's long axis (z of {P}): a pose's twin is ``T @ FLIP``."""


def twin_votes(
    mesh: Mesh,
    T: np.ndarray,
    poses: list[tuple[float, np.ndarray]],
    mask: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    color: np.ndarray | None = None,
    *,
    k: int = 5,
    near_m: float = 0.015,
    near_deg: float = 20.0,
) -> list[tuple[float, int]]:
    """The twin test (:func:`twin_costs`) repeated at the ``k`` best-scored of ``poses`` near ``T`` or its
    twin: one pose's test decides on a margin that a pose error of a millimetre or two degrees can flip
    (a mesh nearly symmetric under the half turn), several neighbouring poses of the same search that all
    agree do not.

    Parameters
    ----------
    mesh : Mesh
        The model, metres.
    T : ndarray
        (4, 4) T_C_M, the pose the votes are for (its twin is ``T @ FLIP``).
    poses : list of (float, ndarray)
        (score, (4, 4) pose) pairs, e.g. a search's refined poses; those within ``near_m`` metres and
        ``near_deg`` degrees of ``T`` or of ``T @ FLIP`` vote, the best-scored ``k`` of them.
    mask, depth, K, color
        As for :func:`twin_costs`.

    Returns
    -------
    list of (float, int)
        Per voter: how much more the twin of ``T`` costs than ``T`` by that voter's test (its cost
        difference, signed: negative means the voter prefers the twin), and the voter's number of visible
        differing pixels; best-scored voter first.
    """

    def near(X: np.ndarray, ref: np.ndarray) -> bool:
        dt, da = pose_difference(X, ref)
        return dt <= near_m and da <= near_deg

    votes: list[tuple[float, int]] = []
    for _score, X in sorted(poses, key=lambda p: -p[0]):
        same = near(X, T)
        if not same and not near(X, T @ FLIP):
            continue
        a, b, n = twin_costs(mesh, X, X @ FLIP, mask, depth, K, color)
        votes.append(((b - a) if same else (a - b), n))
        if len(votes) >= k:
            break
    return votes


def half_turn_asymmetry(
    mesh: Mesh, tol_m: float = 0.002, n_samples: int = 40000, seed: int = 0
) -> tuple[float, float]:
    """How much of the mesh changes under a turn of 180 degrees about z of {P} (the probe axis).

    Samples ``n_samples`` points uniformly by area on the mesh, twice (independently), turns the second
    set by the half turn and finds each turned point's nearest point of the first set.

    Parameters
    ----------
    mesh : Mesh
        The probe mesh in {P}, metres.
    tol_m : float
        A turned point farther than this from the mesh counts as differing (about the depth noise of an
        RGB-D camera at arm's length, and the twin test's ``differ_m``).
    n_samples : int
        Points per sample set (the sampling's own spacing must stay well under ``tol_m``).
    seed : int
        Sampling seed.

    Returns
    -------
    geometry, colour : float
        Fractions of the surface area (0..1) whose turned copy is more than ``tol_m`` from the mesh, and
        (0 for a mesh without face colours) whose colour differs from the nearest point's by more than 45
        (sum of absolute RGB differences, the twin test's ``differ_rgb``).
    """
    from scipy.spatial import cKDTree

    tri = mesh.triangles
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if len(tri) == 0 or area.sum() <= 0:
        return 0.0, 0.0
    rng = np.random.default_rng(seed)
    P, iP = sample_surface(mesh, n_samples, rng)
    Q, iQ = sample_surface(mesh, n_samples, rng)
    Q = Q @ FLIP[:3, :3].T
    d, j = cKDTree(P).query(Q)
    geometry = float(np.mean(d > tol_m))
    colour = 0.0
    if mesh.face_colors is not None:
        c = mesh.face_colors.astype(np.float64)
        colour = float(np.mean(np.abs(c[iQ] - c[iP[j]]).sum(axis=1) > 45.0))
    return geometry, colour


def looks_half_turn_symmetric(
    mesh: Mesh, tol_m: float = 0.002, max_fraction: float = 0.005
) -> tuple[bool, float, float]:
    """Whether the camera cannot tell the mesh from its half-turned copy: under ``max_fraction`` of its
    surface differs by more than ``tol_m`` in shape and under ``max_fraction`` in colour
    (:func:`half_turn_asymmetry`). Returns (symmetric, geometry fraction, colour fraction).

    ``max_fraction`` 0.5 %: the default generated probe's orientation ridge is 1.0 % of its surface in
    shape (5 % in colour); the L14-5 STL has 0.05 % beyond 2 mm (its largest difference is 2.4 mm), which
    the twin test cannot tell from a pose error of a millimetre or the sensor's noise."""
    h = hashlib.sha256(mesh.sha256().encode())
    if mesh.face_colors is not None:
        h.update(np.ascontiguousarray(mesh.face_colors).tobytes())
    key = (h.hexdigest(), float(tol_m))
    if key not in _ASYMMETRY:  # reinit.global and detect.divergence both ask, at set-up, of the same mesh
        _ASYMMETRY[key] = half_turn_asymmetry(mesh, tol_m)
    geo, col = _ASYMMETRY[key]
    return geo < max_fraction and col < max_fraction, geo, col


_ASYMMETRY: dict[tuple[str, float], tuple[float, float]] = {}
""":func:`half_turn_asymmetry` of the meshes asked about, by content hash (vertices, faces, colours)."""
