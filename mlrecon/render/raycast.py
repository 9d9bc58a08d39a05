"""Ray-mesh intersection (Moller-Trumbore), the numpy reference the rasterizer is tested against."""

from __future__ import annotations

import numpy as np


def ray_triangle_intersect(
    origins: np.ndarray, dirs: np.ndarray, tri: np.ndarray, *, chunk: int = 256, eps: float = 1e-12
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of each ray with a triangle soup (Moller & Trumbore 1997), vectorised.

    Parameters
    ----------
    origins, dirs : ndarray
        (R, 3) ray origins and directions (not necessarily unit), metres.
    tri : ndarray
        (M, 3, 3) triangle vertices, metres.
    chunk : int
        Rays evaluated against all triangles at once.
    eps : float
        Determinant threshold below which a ray counts as parallel to a triangle.

    Returns
    -------
    t : ndarray
        (R,) ray parameter of the nearest hit (point = origin + t * dir); +inf where the ray misses.
    face : ndarray
        (R,) index of the hit triangle; -1 where the ray misses.
    """
    o = np.asarray(origins, float).reshape(-1, 3)
    d = np.asarray(dirs, float).reshape(-1, 3)
    tri = np.asarray(tri, float).reshape(-1, 3, 3)
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    t_out = np.full(len(o), np.inf)
    f_out = np.full(len(o), -1, np.int64)
    for s in range(0, len(o), chunk):
        oo, dd = o[s : s + chunk, None, :], d[s : s + chunk, None, :]
        pvec = np.cross(dd, e2[None])
        det = np.sum(e1[None] * pvec, axis=-1)
        ok = np.abs(det) > eps
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = oo - v0[None]
        u = np.sum(tvec * pvec, axis=-1) * inv
        qvec = np.cross(tvec, e1[None])
        v = np.sum(dd * qvec, axis=-1) * inv
        t = np.sum(e2[None] * qvec, axis=-1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t = np.where(hit, t, np.inf)
        j = np.argmin(t, axis=1)
        t_out[s : s + chunk] = t[np.arange(len(j)), j]
        f_out[s : s + chunk] = np.where(np.isfinite(t_out[s : s + chunk]), j, -1)
    return t_out, f_out


def camera_rays(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Directions (N, 3) in {C} through pixels (u, v), with z = 1 (so t is the depth z)."""
    Kinv = np.linalg.inv(np.asarray(K, float))
    pix = np.stack([np.asarray(u, float), np.asarray(v, float), np.ones(np.size(u))], axis=1)
    return pix @ Kinv.T
