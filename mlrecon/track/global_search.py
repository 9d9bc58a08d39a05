"""Global pose search from a mask and an RGB-D frame (first pose and re-initialisation).

1. Hypotheses: every view of the sparse view model (directions on a sphere) times ``n_inplane`` rotations
   about the viewing ray. Each rotation puts the model so that the camera sees it from that view; the
   translation makes the view's visible-surface centroid coincide with the centroid of the masked depth
   (``t = c_cloud - R c_view``), and also shifted along the probe axis (``axis_shifts``, fractions of the
   mesh length): with the hand over one end of the probe the cloud is the other end.
2. Coarse score of all hypotheses at once from the sparse points: the view's surface points must land in
   the mask on a measured depth that agrees (truncated absolute depth error), its contour points on the
   mask's boundary (truncated distance transform). Two candidate lists: the strict cost (a point hidden
   behind a nearer measurement is a miss) on the unshifted hypotheses, and the occlusion-tolerant cost
   (hidden points cost ``occluded_cost``) on all of them.
3. The best candidates of each list get a quick depth-only ICG refinement and are re-scored the same way;
   the best ``n_refine`` of each, started at ``axis_turns`` turns about the probe axis, and the 180-degree
   twins of their results are refined on depth (``refine_region`` adds the colour contour term) and
   scored by rendering the mesh (:func:`render_score`: mask IoU, depth agreement and, where the mesh has
   colours, colour agreement).
4. The best pose and its 180-degree twin are compared on the pixels where their renderings differ
   (:func:`~mlrecon.track.twin.twin_costs`): the probe's asymmetric parts decide (``twin_check``). The test
   is repeated at the ``twin_voters`` best refined poses near the best or its twin
   (:func:`~mlrecon.track.twin.twin_votes`); the twin wins when the votes' margins sum in its favour, and
   ``SearchResult.twin_votes`` keeps every vote so that a caller can ask whether they all agree.
5. ``SearchResult.rival_score`` is the best score of a refined pose far from the best and from its twin:
   a caller rejects the search when a rival comes too close (the frame does not decide the pose).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from mlrecon.geometry.transforms import make_T, pose_difference, rotation_angle, so3_exp
from mlrecon.render.mesh import Mesh
from mlrecon.render.rasterizer import render
from mlrecon.track.divergence import backproject_mask
from mlrecon.track.icg import ICGConfig, ICGTracker
from mlrecon.track.twin import FLIP, twin_pixels, twin_votes
from mlrecon.track.view_model import ViewModel, view_pose

OCCLUDED_COST = 1.0
"""Coarse cost of a model point hidden behind a nearer measurement (1 = as bad as a miss)."""


@dataclasses.dataclass
class SearchResult:
    """Best pose ``T`` (4, 4) T_C_M (None if nothing fitted), its ``score`` in [0, 1], ``iou``, the depth
    agreement ``depth_score``, the number of hypotheses tried, and ``rival_score``: the best score of a
    refined pose that differs from ``T`` (and from its 180-degree twin) by more than 10 mm or 10 degrees
    (0 if none): a rival within a few hundredths of ``score`` means the frame does not decide the pose;
    ``twin_margin``: how much more the twin costs than ``T`` in the twin test (NaN without it), and
    ``twin_pixels``: (all, visible) pixels telling ``T`` from its twin
    (:func:`~mlrecon.track.twin.twin_pixels`); ``tried``: every refined pose as (score, (4, 4) pose), in
    the order tried; ``twin_votes``: per voter of the twin test (:func:`~mlrecon.track.twin.twin_votes`),
    how much more ``T``'s twin costs than ``T`` (negative: that voter prefers the twin) and its visible
    differing pixels. ``twin_margin`` is the smallest vote (negative when the votes disagree)."""

    T: np.ndarray | None
    score: float
    iou: float
    depth_score: float
    n_hypotheses: int
    rival_score: float = 0.0
    twin_margin: float = float("nan")
    twin_pixels: tuple[int, int] = (0, 0)
    tried: list[tuple[float, np.ndarray]] = dataclasses.field(default_factory=list)
    twin_votes: list[tuple[float, int]] = dataclasses.field(default_factory=list)


def _rot_a_to_b(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` to unit vector ``b`` (3, 3)."""
    v = np.cross(a, b)
    s = float(np.linalg.norm(v))
    c = float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        return so3_exp(np.pi * axis / np.linalg.norm(axis))
    return so3_exp(v / s * np.arctan2(s, c))


def hypotheses(vm: ViewModel, ray: np.ndarray, n_inplane: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotations R_C_M of all (view, in-plane) hypotheses for an object seen along the camera ray ``ray``.

    Returns
    -------
    R : ndarray
        (V * n_inplane, 3, 3).
    view : ndarray
        (V * n_inplane,) view index of each hypothesis.
    """
    ray = ray / np.linalg.norm(ray)
    A = _rot_a_to_b(np.array([0.0, 0.0, 1.0]), ray)
    rolls = [so3_exp(ray * a) for a in np.arange(n_inplane) * (2 * np.pi / n_inplane)]
    Rs, views = [], []
    for i, d in enumerate(vm.directions):
        R_v = view_pose(d, vm.center, 1.0)[:3, :3]  # virtual camera looking at the model along its z
        for Rr in rolls:
            Rs.append(Rr @ A @ R_v)
            views.append(i)
    return np.asarray(Rs), np.asarray(views)


def coarse_scores(
    R: np.ndarray,
    t: np.ndarray,
    views: np.ndarray,
    vm: ViewModel,
    mask: np.ndarray,
    depth: np.ndarray,
    dist_out: np.ndarray,
    K: np.ndarray,
    trunc_m: float = 0.02,
    trunc_px: float = 20.0,
    occlusion_m: float = 0.004,
    occluded_cost: float = OCCLUDED_COST,
    occluded_contour: bool = False,
) -> np.ndarray:
    """Cost (lower is better) of every hypothesis from its view's sparse points.

    Parameters
    ----------
    R, t : ndarray
        (N, 3, 3) rotations and (N, 3) translations T_C_M.
    views : ndarray
        (N,) view index per hypothesis.
    mask : ndarray
        (H, W) bool segmentation.
    depth : ndarray
        (H, W) metres.
    dist_out : ndarray
        (H, W) distance (pixels) to the mask's boundary.
    K : ndarray
        (3, 3).
    occluded_cost : float
        Cost of a surface point hidden behind a nearer measurement by more than ``occlusion_m``.
    occluded_contour : bool
        Also cost a contour point so hidden (outside the mask) at most ``occluded_cost``.

    Returns
    -------
    ndarray
        (N,) cost in [0, 2].
    """
    H, W = mask.shape
    sp = vm.surface_points[views]  # (N, S, 3)
    cp = vm.contour_points[views]
    Rt = np.swapaxes(R, 1, 2)
    ps = np.matmul(sp, Rt) + t[:, None, :]  # (N, S, 3), as einsum("nij,nsj->nsi") but much faster
    pc = np.matmul(cp, Rt) + t[:, None, :]

    def proj(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = np.maximum(p[..., 2], 1e-3)
        u = np.rint(K[0, 0] * p[..., 0] / z + K[0, 2]).astype(np.int64)
        v = np.rint(K[1, 1] * p[..., 1] / z + K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (p[..., 2] > 1e-3)
        return np.clip(u, 0, W - 1), np.clip(v, 0, H - 1), inside

    u, v, ins = proj(ps)
    zm = depth[v, u]
    good = ins & mask[v, u] & (zm > 0)
    err = np.where(good, np.minimum(np.abs(zm - ps[..., 2]), trunc_m) / trunc_m, 1.0)
    # a model point behind a nearer measurement (the hand) is unknown, not wrong
    occluded = ins & (zm > 0) & (zm < ps[..., 2] - occlusion_m) & ~good
    err = np.where(occluded, occluded_cost, err)
    uc, vc, insc = proj(pc)
    cerr = np.where(insc, np.minimum(dist_out[vc, uc], trunc_px) / trunc_px, 1.0)
    if occluded_contour:
        # a contour point behind a nearer measurement outside the mask (the hand) has no boundary to meet
        zc = depth[vc, uc]
        hidden = insc & (zc > 0) & (zc < pc[..., 2] - occlusion_m) & ~mask[vc, uc]
        cerr = np.where(hidden, np.minimum(cerr, occluded_cost), cerr)
    return np.asarray(err.mean(axis=1) + cerr.mean(axis=1))


def render_score(
    mesh: Mesh,
    T: np.ndarray,
    mask: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    trunc_m: float = 0.01,
    color: np.ndarray | None = None,
    occlusion_m: float = 0.004,
    trunc_rgb: float = 60.0,
) -> tuple[float, float, float]:
    """(score, IoU, depth agreement) of pose ``T`` by rendering the mesh.

    ``score = IoU * depth agreement * (0.5 + 0.5 * colour agreement)``, the colour agreement (1 without
    ``color``) being the truncated RGB match (after one gain for the exposure) of the rendered mesh
    colours with the observed colours where both see the probe: it tells a pose from its near-symmetric
    twin (a probe turned by 180 degrees about its axis) when the mesh carries colours. Rendered pixels
    behind a nearer measurement (an occluder such as the hand, by more than ``occlusion_m``) are left out of
    the IoU, and so are rendered pixels on depth holes outside the mask, so that a correct pose of a partly
    hidden probe still scores high.
    """
    H, W = mask.shape
    r = render(mesh, T, K, W, H)
    occluded = r.mask & (depth > 0) & (depth < r.depth - occlusion_m)
    unknown = r.mask & (depth <= 0) & ~mask  # depth holes (projector shadows) outside the mask
    vis = r.mask & ~occluded & ~unknown
    inter = vis & mask
    union = vis | mask
    iou = float(inter.sum()) / max(float(union.sum()), 1.0)
    both = inter & (depth > 0)
    if not np.any(both):
        return 0.0, iou, 0.0
    dz = np.abs(r.depth[both].astype(np.float64) - depth[both])
    dscore = float(np.mean(1.0 - np.minimum(dz, trunc_m) / trunc_m))
    cscore = 1.0
    if color is not None:
        obs = color[both].astype(np.float64)
        ren = r.color[both].astype(np.float64)
        gain = obs.mean() / max(ren.mean(), 1.0)  # exposure / lighting level
        dc = np.abs(obs - gain * ren).sum(axis=-1)
        cscore = float(np.mean(1.0 - np.minimum(dc, trunc_rgb) / trunc_rgb))
    return iou * dscore * (0.5 + 0.5 * cscore), iou, dscore


def rival_score(
    T: np.ndarray, tried: list[tuple[float, np.ndarray]], min_m: float = 0.010, min_deg: float = 10.0
) -> float:
    """Best score among ``tried`` (score, (4, 4) pose) pairs whose pose differs from ``T`` and from ``T``'s
    180-degree twin about z by more than ``min_m`` metres or ``min_deg`` degrees (0 if none)."""
    out = 0.0
    for score, X in tried:
        far = True
        for ref in (T, T @ FLIP):
            dt, da = pose_difference(X, ref)
            far &= dt > min_m or da > min_deg
        if far:
            out = max(out, score)
    return out


def _same_start(A: np.ndarray, B: np.ndarray, max_m: float, max_deg: float, axis_turns: int = 4) -> bool:
    """Whether poses ``A`` and ``B`` (4, 4) are one start of the full refinement: within ``max_m`` metres
    and, up to a multiple of ``360 / axis_turns`` degrees about z of {P} (the turns every start is refined
    from anyway), ``max_deg`` degrees."""
    if np.linalg.norm(A[:3, 3] - B[:3, 3]) > max_m:
        return False
    D = A[:3, :3].T @ B[:3, :3]
    n = max(int(axis_turns), 1)
    for k in range(n):
        if np.degrees(rotation_angle(D @ so3_exp(np.array([0.0, 0.0, 2 * np.pi * k / n])))) <= max_deg:
            return True
    return False


def global_search(
    vm: ViewModel,
    mesh: Mesh,
    mask: np.ndarray,
    depth: np.ndarray,
    color: np.ndarray | None,
    K: np.ndarray,
    *,
    n_inplane: int = 12,
    n_candidates: int = 96,
    n_refine: int = 3,
    refine_frames: int = 3,
    d_min: float = 0.1,
    d_max: float = 2.0,
    min_pixels: int = 50,
    view_stride: int = 1,
    axis_shifts: tuple[float, ...] = (-0.4, -0.2, 0.2, 0.4),
    axis_turns: int = 4,
    twin_check: bool = True,
    occluded_cost: float = 0.5,
    refine_region: bool = False,
    occluded_contour: bool = True,
    axis_sweep_deg: tuple[float, ...] = (),
    point_stride: int = 2,
    twin_voters: int = 5,
    vote_m: float = 0.015,
    vote_deg: float = 20.0,
    distinct_m: float = 0.0,
    distinct_deg: float = 20.0,
) -> SearchResult:
    """Find the object's pose from its segmentation and the depth (see the module docstring).

    Parameters
    ----------
    vm : ViewModel
        Sparse views of the model.
    mesh : Mesh
        The model (for the final rendering score).
    mask : ndarray
        (H, W) bool or uint8 segmentation of the object.
    depth : ndarray
        (H, W) metres, 0 = no data.
    color : ndarray or None
        (H, W, 3) uint8 (the refinement's region term uses it where given).
    K : ndarray
        (3, 3) intrinsics.
    n_inplane : int
        In-plane rotations per view.
    n_candidates : int
        Best coarse hypotheses given a quick depth-only refinement and re-scored.
    n_refine : int
        Best re-scored hypotheses fully refined and render-scored.
    refine_frames : int
        ICG tracking calls per refined hypothesis.
    d_min, d_max : float
        Valid depth window, metres.
    min_pixels : int
        Fewest valid masked depth pixels to attempt a search.
    view_stride : int
        Use every ``view_stride``-th view of the view model (coarser, faster search).
    axis_shifts : tuple of float
        Extra translation hypotheses shifted along the probe axis by these fractions of the mesh length.
    axis_turns : int
        Starting turns about the probe axis for each fully refined candidate (2: the candidate and its
        180-degree twin; 4: also the quarter turns).
    twin_check : bool
        Decide between the best pose and its 180-degree twin by :func:`~mlrecon.track.twin.twin_costs`.
    occluded_cost : float
        Coarse cost of a model point hidden behind a nearer measurement (0: unknown, 1: as bad as a miss).
    occluded_contour : bool
        Treat hidden contour points like hidden surface points in the coarse cost.
    axis_sweep_deg : tuple of float
        After the candidates, the best pose is also tried turned about the probe axis by these angles
        (degrees), each refined and render-scored: with most of the probe hidden the refinement hardly
        turns a pose about the axis, so coarse starts 30 degrees apart leave it tens of degrees off.
    point_stride : int
        The coarse cost of all hypotheses uses every ``point_stride``-th point of each view.
    twin_voters : int
        The twin test is run at this many of the best refined poses within ``vote_m`` metres and
        ``vote_deg`` degrees of the best pose or its twin (1: at the best pose only, the older rule).
    distinct_m, distinct_deg : float
        With ``distinct_m`` > 0, the ``n_refine`` starts of each list skip a quick-refined candidate within
        ``distinct_m`` metres and ``distinct_deg`` degrees of a start already taken, up to a multiple of
        ``360 / axis_turns`` degrees about the probe axis (those turns are refined from every start
        anyway): the best few after the quick refinement are often one basin, and the truth's is then
        never fully refined.
    refine_region : bool
        Use the tracker's region (colour contour) term in the full refinement too. Off by default: with
        the hand over much of the probe it drags even the true pose away (on the development scans, three
        frames from the truth ended 8-64 mm and 18-110 deg off where depth alone stayed within 1-10 mm and
        a few degrees).

    Returns
    -------
    SearchResult
    """
    m = np.asarray(mask) != 0
    depth = np.asarray(depth, np.float64)
    P = backproject_mask(m, depth, K, d_min, d_max, stride=2)
    if len(P) < max(min_pixels // 4, 10):
        return SearchResult(None, 0.0, 0.0, 0.0, 0)
    # robust centroid: drop points far from the median depth (background leaking into the mask)
    zmed = np.median(P[:, 2])
    extent = float(np.linalg.norm(vm.bbox_dims))
    P = P[np.abs(P[:, 2] - zmed) < extent]
    c = P.mean(axis=0)
    ps = max(int(point_stride), 1)  # the coarse cost ranks; every second point does
    sub = ViewModel(
        vm.directions[::view_stride],
        vm.surface_points[::view_stride, ::ps],
        vm.surface_normals[::view_stride, ::ps],
        vm.contour_points[::view_stride, ::ps],
        vm.contour_normals[::view_stride, ::ps],
        vm.center,
        vm.bbox_dims,
        vm.visible_centroids[::view_stride],
    )
    R, views = hypotheses(sub, c, n_inplane)
    t = c[None, :] - np.einsum("nij,nj->ni", R, sub.visible_centroids[views])
    if axis_shifts:
        # the hand often hides the middle of the probe, so the visible centroid may sit towards either end:
        # also try the translation shifted along the probe's long axis (z of {P})
        zax = R[:, :, 2]
        shifts = [0.0] + [f * float(vm.bbox_dims[2]) for f in axis_shifts]
        R = np.concatenate([R] * len(shifts))
        views = np.concatenate([views] * len(shifts))
        t = np.concatenate([t + sh * zax for sh in shifts])
    boundary = m ^ ndimage.binary_erosion(m)
    dist_out = ndimage.distance_transform_edt(~boundary)
    n_plain = len(R) // (len(axis_shifts) + 1)  # the unshifted hypotheses come first

    def cost_of(
        Rs: np.ndarray, ts: np.ndarray, vs: np.ndarray, tolerant: bool, view_model: ViewModel
    ) -> np.ndarray:
        out = np.empty(len(Rs))
        for s in range(0, len(Rs), 512):
            sl = slice(s, s + 512)
            out[sl] = coarse_scores(
                Rs[sl],
                ts[sl],
                vs[sl],
                view_model,
                m,
                depth,
                dist_out,
                K,
                occluded_cost=occluded_cost if tolerant else OCCLUDED_COST,
                occluded_contour=occluded_contour and tolerant,
            )
        return out

    # two candidate lists: the strict cost (a hidden point is a miss) on the unshifted hypotheses, which
    # suits a probe in plain view, and the occlusion-tolerant cost on all of them (shifted along the axis,
    # hidden points cost ``occluded_cost``), which suits a probe mostly under the hand; half the candidates
    # and ``n_refine`` full refinements each
    tolerant_needed = bool(axis_shifts) or occluded_cost != OCCLUDED_COST or occluded_contour
    lists = [
        (False, np.argsort(cost_of(R[:n_plain], t[:n_plain], views[:n_plain], False, sub), kind="stable"))
    ]
    if tolerant_needed:
        lists.append((True, np.argsort(cost_of(R, t, views, True, sub), kind="stable")))
    # stage 2: a quick depth-only ICG refinement of the best coarse hypotheses, then re-scored
    depth32 = depth.astype(np.float32)
    img = color if color is not None else np.zeros(depth.shape + (3,), np.uint8)
    quick = ICGConfig(use_region=False, n_passes=3, min_valid_fraction=0.0, min_valid_points=0)
    per_list = max(n_candidates // len(lists), 1)
    starts: list[np.ndarray] = []
    seen: set[int] = set()
    for tolerant, order in lists:
        refined = []
        for k in [int(k) for k in order if int(k) not in seen][:per_list]:
            seen.add(k)
            tr = ICGTracker(vm, K, quick)
            tr.reset(make_T(R[k], t[k]))
            T = tr.track(img, depth32).T
            i = vm.closest_view(T)
            cost = cost_of(T[None, :3, :3], T[None, :3, 3], np.array([i]), tolerant, vm)[0]
            refined.append((float(cost), T))
        refined.sort(key=lambda x: x[0])
        picked: list[np.ndarray] = []
        for _, T in refined:
            if len(picked) >= n_refine:
                break
            if distinct_m > 0 and any(
                _same_start(T, X, distinct_m, distinct_deg, axis_turns) for X in picked + starts
            ):
                continue
            picked.append(T)
        starts += picked
    # stage 3: full refinement and a rendered score of the best few
    cfg = ICGConfig(
        use_region=refine_region and color is not None, min_valid_fraction=0.0, min_valid_points=0
    )
    best = SearchResult(None, 0.0, 0.0, 0.0, len(R))

    def refine_and_score(T0: np.ndarray) -> tuple[float, np.ndarray]:
        nonlocal best
        tr = ICGTracker(vm, K, cfg)
        tr.reset(T0, color)
        T = T0
        for _ in range(refine_frames):
            T = tr.track(img, depth32).T
        score, iou, ds = render_score(mesh, T, m, depth, K, color=color)
        tried.append((score, T))
        if score > best.score:
            best = SearchResult(T, score, iou, ds, len(R))
        return score, T

    tried: list[tuple[float, np.ndarray]] = []

    turns = [
        make_T(so3_exp(np.array([0.0, 0.0, 2 * np.pi * k / axis_turns])), np.zeros(3))
        for k in range(axis_turns)
    ]
    for T_c in starts:
        # each candidate turned about the probe axis (z of {P}) by multiples of 360 / axis_turns degrees,
        # each refined and then its refined result's 180-degree twin too: every linear probe is nearly
        # symmetric under that turn, and with the hand hiding much of it a probe seen turned by a quarter
        # turn (face width and thickness swapped) often fits the coarse scores better than the truth
        for T_turn in turns:
            _, T_a = refine_and_score(T_c @ T_turn)
            refine_and_score(T_a @ FLIP)
    if best.T is not None and axis_sweep_deg:
        T_best = best.T
        for a in axis_sweep_deg:
            refine_and_score(T_best @ make_T(so3_exp(np.array([0.0, 0.0, np.radians(a)])), np.zeros(3)))
    if best.T is not None:
        best.rival_score = rival_score(best.T, tried)
    best.tried = tried
    if best.T is not None and twin_check:
        # the whole-image score hardly tells the best pose from its 180-degree twin: let the pixels where
        # the two differ (the probe's asymmetric parts) decide, at several of the search's poses near it
        votes = twin_votes(
            mesh,
            best.T,
            tried,
            m,
            depth,
            K,
            color,
            k=max(int(twin_voters), 1),
            near_m=vote_m,
            near_deg=vote_deg,
        )
        if sum(v for v, _n in votes) < 0:
            T_twin = best.T @ FLIP
            score, iou, ds = render_score(mesh, T_twin, m, depth, K, color=color)
            best = SearchResult(T_twin, score, iou, ds, len(R), best.rival_score, tried=tried)
            votes = [(-v, n) for v, n in votes]
        best.twin_votes = votes
        best.twin_margin = min((v for v, _n in votes), default=float("nan"))
        T_fin = best.T
        assert T_fin is not None
        best.twin_pixels = twin_pixels(mesh, T_fin, T_fin @ FLIP, depth, K, color=color, mask=m)
    return best


def polish(
    vm: ViewModel,
    K: np.ndarray,
    T: np.ndarray,
    color: np.ndarray,
    depth: np.ndarray,
    *,
    frames: int = 3,
    max_m: float = 0.01,
    max_deg: float = 10.0,
) -> tuple[np.ndarray, bool]:
    """Refine an accepted search pose on its own frame with the tracker's full terms (depth and the colour
    region term) for ``frames`` tracking calls.

    The search refines on depth only (with the hand over the probe the region term can drag a pose far
    away), which leaves the pose a few degrees off about the probe axis, where depth hardly constrains it
    and the silhouette (region term) does. A polished pose that moved more than ``max_m`` metres or
    ``max_deg`` degrees from ``T`` is the region term being dragged, not a polish: ``T`` is kept.

    Parameters
    ----------
    vm : ViewModel
        The probe's sparse view model.
    K : ndarray
        (3, 3) intrinsics.
    T : ndarray
        (4, 4) T_C_M, the search's pose.
    color : ndarray
        (H, W, 3) uint8 RGB of the frame.
    depth : ndarray
        (H, W) metres.

    Returns
    -------
    T_polished : ndarray
        (4, 4), ``T`` itself where the polish moved too far.
    moved : bool
        Whether the polished pose was kept.
    """
    tr = ICGTracker(vm, K, ICGConfig(use_region=True, min_valid_fraction=0.0, min_valid_points=0))
    tr.reset(T, color)
    X = T
    d32 = np.asarray(depth, np.float32)
    for _ in range(max(int(frames), 0)):
        X = tr.track(color, d32).T
    dt, da = pose_difference(X, T)
    if dt > max_m or da > max_deg:
        return np.asarray(T, float), False
    return np.asarray(X, float), True
