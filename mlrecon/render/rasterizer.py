"""A vectorised numpy z-buffer rasterizer for pinhole cameras.

Triangles are rasterised as row spans, all at once: for every (triangle, row) of the triangle's pixel bounding
box the three barycentric (edge-function) constraints, each linear in u on that row, give the span of
covered pixel centres; the spans' pixels are then expanded in batches. Depth is the exact perspective depth
(``1/z`` is affine in screen space for a planar triangle), and the nearest candidate per pixel wins
(``np.minimum.at``, ties broken towards the higher face index, so results are deterministic). There is no
Python loop over pixels or triangles; the only loop is over batches of at most ``max_candidates`` pixels.

Conventions: pixel centres at integer coordinates (u = column, v = row); a pixel is covered when its centre
lies inside the projected triangle (both windings are drawn: no back-face culling, so open meshes render).
Triangles with any vertex nearer than ``near`` metres are dropped (no clipping; the simulator's scenes and
the tracker's crops never need it). Depth is the camera-frame z in metres, 0 where nothing was drawn.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from mlrecon.render.mesh import Mesh

DEFAULT_COLOR = (170, 170, 170)


@dataclasses.dataclass
class RenderResult:
    """What :func:`render` draws.

    Attributes
    ----------
    color : ndarray
        (H, W, 3) uint8 shaded colour; ``background`` where empty.
    depth : ndarray
        (H, W) float32 camera-frame z, metres; 0 where empty.
    mask : ndarray
        (H, W) bool, True where a triangle was drawn.
    face_id : ndarray
        (H, W) int32 index of the visible triangle in its mesh; -1 where empty.
    object_id : ndarray
        (H, W) int16 index of the visible object in :func:`render_scene`'s list (0 for :func:`render`); -1
        where empty.
    normals : ndarray
        (H, W, 3) float32 unit normal of the visible triangle in the camera frame, turned towards the camera;
        0 where empty.
    """

    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    face_id: np.ndarray
    object_id: np.ndarray
    normals: np.ndarray


def rasterize_triangles(
    tri_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    near: float = 1e-3,
    max_candidates: int = 2_000_000,
    cull_back: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth-buffer triangles given in the camera frame.

    Parameters
    ----------
    tri_cam : ndarray
        (M, 3, 3) triangle vertices in the camera frame {C} (x right, y down, z forward), metres.
    K : ndarray
        (3, 3) intrinsics, pixels.
    width, height : int
        Image size, pixels.
    near : float
        Triangles with a vertex at z < near (metres) are skipped.
    max_candidates : int
        Upper bound on (triangle, pixel) candidates evaluated at once (memory ~ 80 bytes each).
    cull_back : bool
        Skip triangles facing away from the camera (counter-clockwise = outward winding). About halves the
        work for closed, consistently wound meshes; leave it off for open or inconsistently wound ones.

    Returns
    -------
    depth : ndarray
        (H, W) float64 z of the nearest surface, metres; +inf where empty.
    face : ndarray
        (H, W) int64 index into ``tri_cam`` of the nearest triangle; -1 where empty.
    """
    W, H = int(width), int(height)
    zbuf = np.full(H * W, np.inf)
    fbuf = np.full(H * W, -1, np.int64)
    tri = np.asarray(tri_cam, float).reshape(-1, 3, 3)
    if len(tri) == 0 or W <= 0 or H <= 0:
        return zbuf.reshape(H, W), fbuf.reshape(H, W)
    z = tri[:, :, 2]
    keep = np.all(z > near, axis=1)
    if cull_back:
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        keep &= np.einsum("ij,ij->i", n, tri[:, 0]) < 0
    idx = np.nonzero(keep)[0]
    tri, z = tri[keep], z[keep]
    uvw = tri @ np.asarray(K, float).T
    uv = uvw[:, :, :2] / uvw[:, :, 2:3]  # (M, 3, 2)
    umin = np.clip(np.ceil(uv[:, :, 0].min(1)), 0, W)
    umax = np.clip(np.floor(uv[:, :, 0].max(1)), -1, W - 1)
    vmin = np.clip(np.ceil(uv[:, :, 1].min(1)), 0, H)
    vmax = np.clip(np.floor(uv[:, :, 1].max(1)), -1, H - 1)
    bw = (umax - umin + 1).astype(np.int64)
    bh = (vmax - vmin + 1).astype(np.int64)
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ok = (bw > 0) & (bh > 0) & (np.abs(area2) > 1e-12)
    if not ok.any():
        return zbuf.reshape(H, W), fbuf.reshape(H, W)
    sel = np.nonzero(ok)[0]
    a, b, c, area2 = a[sel], b[sel], c[sel], area2[sel]
    inv_area = 1.0 / area2
    # Barycentric l1 (weight of b) and l2 (weight of c) as affine functions A*u + B*v + C of the pixel:
    # p - a = l1 (b - a) + l2 (c - a), solved by Cramer's rule.
    A1 = (c[:, 1] - a[:, 1]) * inv_area
    B1 = -(c[:, 0] - a[:, 0]) * inv_area
    C1 = -(A1 * a[:, 0] + B1 * a[:, 1])
    A2 = -(b[:, 1] - a[:, 1]) * inv_area
    B2 = (b[:, 0] - a[:, 0]) * inv_area
    C2 = -(A2 * a[:, 0] + B2 * a[:, 1])
    iz = 1.0 / z[sel]  # (m, 3)
    # 1/z = iz0 + l1 (iz1 - iz0) + l2 (iz2 - iz0), affine in (u, v).
    d1 = iz[:, 1] - iz[:, 0]
    d2 = iz[:, 2] - iz[:, 0]
    AZ = A1 * d1 + A2 * d2
    BZ = B1 * d1 + B2 * d2
    CZ = iz[:, 0] + C1 * d1 + C2 * d2
    v0 = vmin[sel].astype(np.int64)
    bhs = bh[sel]
    ulo, uhi = umin[sel], umax[sel]
    face_of = idx[sel]
    eps = -1e-9
    # Stage 1: one entry per (triangle, row) with the row's span of u where all three barycentric
    # constraints hold: l1 >= 0, l2 >= 0 and l0 = 1 - l1 - l2 >= 0, each linear in u on a fixed row.
    tr = np.repeat(np.arange(len(sel)), bhs)
    row = v0[tr] + (np.arange(tr.size) - np.repeat(np.cumsum(bhs) - bhs, bhs))
    fr = row.astype(np.float64)
    lo = ulo[tr].astype(np.float64)
    hi = uhi[tr].astype(np.float64)
    A0, B0, C0 = -(A1 + A2), -(B1 + B2), 1.0 - (C1 + C2)
    for A, B, C in ((A1, B1, C1), (A2, B2, C2), (A0, B0, C0)):
        a = A[tr]
        rhs = eps - (B[tr] * fr + C[tr])  # a * u >= rhs
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = rhs / a
        pos, neg = a > 1e-15, a < -1e-15
        lo = np.where(pos, np.maximum(lo, np.ceil(bound - 1e-9)), lo)
        hi = np.where(neg, np.minimum(hi, np.floor(bound + 1e-9)), hi)
        flat_out = ~pos & ~neg & (rhs > 0)
        hi = np.where(flat_out, lo - 1, hi)
    span = np.maximum(hi - lo + 1, 0).astype(np.int64)
    keep_rows = span > 0
    tr, row, lo, span = tr[keep_rows], row[keep_rows], lo[keep_rows].astype(np.int64), span[keep_rows]
    # Stage 2: the pixels of the spans, in batches of at most max_candidates.
    cum = np.cumsum(span)
    start = 0
    while start < len(span):
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + max_candidates, side="right")), start + 1)
        cnt = span[start:stop]
        rr = np.repeat(np.arange(start, stop), cnt)
        k = np.arange(rr.size, dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        rep = tr[rr]
        pu = lo[rr] + k
        pv = row[rr]
        izp = AZ[rep] * pu + BZ[rep] * pv + CZ[rep]
        good = izp > 0
        rep, izp = rep[good], izp[good]
        pix = pv[good] * W + pu[good]
        zc = 1.0 / izp
        np.minimum.at(zbuf, pix, zc)
        hit = zc <= zbuf[pix]
        np.maximum.at(fbuf, pix[hit], face_of[rep[hit]])
        start = stop
    return zbuf.reshape(H, W), fbuf.reshape(H, W)


def _shade(
    base: np.ndarray, normals_cam: np.ndarray, centroids_cam: np.ndarray, ambient: float
) -> np.ndarray:
    """Flat headlight shading per face: colour * (ambient + (1 - ambient) |n . view|), uint8 (M, 3)."""
    view = centroids_cam / np.maximum(np.linalg.norm(centroids_cam, axis=1, keepdims=True), 1e-12)
    lam = np.abs(np.sum(normals_cam * view, axis=1))
    f = ambient + (1.0 - ambient) * lam
    return np.clip(base.astype(np.float64) * f[:, None], 0, 255).astype(np.uint8)


def render_scene(
    items: Sequence[tuple[Mesh, np.ndarray, Sequence[int] | np.ndarray | None]],
    K: np.ndarray,
    width: int,
    height: int,
    *,
    background: Sequence[int] = (0, 0, 0),
    ambient: float = 0.35,
    near: float = 1e-3,
    cull_back: bool = False,
) -> RenderResult:
    """Render several meshes, each at its own pose, into one image with a shared z-buffer.

    Parameters
    ----------
    items : sequence of (Mesh, T_C_M, color)
        Mesh, its (4, 4) pose in the camera frame (maps mesh points to {C}, metres), and an RGB colour for
        the whole object, or None to use the mesh's face colours (or the default grey).
    K : ndarray
        (3, 3) camera intrinsics, pixels.
    width, height : int
        Image size, pixels.
    background : (3,) int
        Colour of empty pixels.
    ambient : float
        Ambient share of the flat headlight shading, in [0, 1].
    near : float
        Near distance, metres; triangles closer than this are skipped.
    cull_back : bool
        Skip back faces (see :func:`rasterize_triangles`).

    Returns
    -------
    RenderResult
        ``face_id`` indexes the faces of the object named by ``object_id``.
    """
    tris, cols, obj, fidx = [], [], [], []
    for i, (mesh, T, color) in enumerate(items):
        T = np.asarray(T, float)
        v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
        tris.append(v[mesh.faces])
        m = len(mesh.faces)
        if color is not None:
            cols.append(np.tile(np.asarray(color, np.uint8).reshape(1, 3), (m, 1)))
        elif mesh.face_colors is not None:
            cols.append(mesh.face_colors)
        else:
            cols.append(np.tile(np.asarray(DEFAULT_COLOR, np.uint8).reshape(1, 3), (m, 1)))
        obj.append(np.full(m, i, np.int16))
        fidx.append(np.arange(m, dtype=np.int32))
    H, W = int(height), int(width)
    tri = np.concatenate(tris) if tris else np.zeros((0, 3, 3))
    zbuf, fbuf = rasterize_triangles(tri, K, W, H, near=near, cull_back=cull_back)
    mask = fbuf >= 0
    color = np.empty((H, W, 3), np.uint8)
    color[:] = np.asarray(background, np.uint8)
    depth = np.zeros((H, W), np.float32)
    face_id = np.full((H, W), -1, np.int32)
    object_id = np.full((H, W), -1, np.int16)
    normals = np.zeros((H, W, 3), np.float32)
    if mask.any():
        f = fbuf[mask]
        # Shade and orient each visible face once, then scatter to its pixels.
        uf, inv = np.unique(f, return_inverse=True)
        t = tri[uf]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        cen = t.mean(axis=1)
        n *= np.where(np.sum(n * cen, axis=1) > 0, -1.0, 1.0)[:, None]  # turn towards the camera
        allcol = np.concatenate(cols)
        color[mask] = _shade(allcol[uf], n, cen, ambient)[inv]
        depth[mask] = zbuf[mask].astype(np.float32)
        face_id[mask] = np.concatenate(fidx)[f]
        object_id[mask] = np.concatenate(obj)[f]
        normals[mask] = n.astype(np.float32)[inv]
    return RenderResult(color, depth, mask, face_id, object_id, normals)


def render(
    mesh: Mesh,
    T_C_M: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    colors: Sequence[int] | np.ndarray | None = None,
    background: Sequence[int] = (0, 0, 0),
    ambient: float = 0.35,
    near: float = 1e-3,
    cull_back: bool = False,
) -> RenderResult:
    """Render one mesh at pose ``T_C_M`` to colour, depth and mask.

    Parameters
    ----------
    mesh : Mesh
        The model, metres.
    T_C_M : ndarray
        (4, 4) pose of the mesh in the camera frame.
    K : ndarray
        (3, 3) intrinsics, pixels. For a crop, shift the principal point (``cx - u0``, ``cy - v0``).
    width, height : int
        Output size, pixels.
    colors : (3,) or (M, 3) uint8, optional
        One colour for the whole mesh or one per face; default the mesh's face colours or grey.
    cull_back : bool
        Skip back faces: about twice as fast for closed, consistently wound meshes.

    Returns
    -------
    RenderResult
    """
    if colors is not None and np.asarray(colors).ndim == 2:
        mesh = Mesh(mesh.vertices, mesh.faces, np.asarray(colors, np.uint8))
        colors = None
    return render_scene(
        [(mesh, T_C_M, colors)],
        K,
        width,
        height,
        background=background,
        ambient=ambient,
        near=near,
        cull_back=cull_back,
    )


def composite(base: RenderResult, over: RenderResult, object_offset: int = 0) -> RenderResult:
    """Z-merge two renders of the same camera: ``over`` wins wherever it is nearer (or ``base`` is empty).

    Used to render a static scene once and add moving objects per frame. ``over``'s object ids are shifted
    by ``object_offset``.
    """
    take = over.mask & (~base.mask | (over.depth < base.depth))
    color = base.color.copy()
    color[take] = over.color[take]
    depth = base.depth.copy()
    depth[take] = over.depth[take]
    face_id = base.face_id.copy()
    face_id[take] = over.face_id[take]
    object_id = base.object_id.copy()
    object_id[take] = over.object_id[take] + object_offset
    normals = base.normals.copy()
    normals[take] = over.normals[take]
    return RenderResult(color, depth, base.mask | over.mask, face_id, object_id, normals)
