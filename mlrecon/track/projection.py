"""Pinhole projection of camera-frame points and the measured depth under them, shared by the tracker's
depth term (:mod:`mlrecon.track.icg`) and the attached surface (:mod:`mlrecon.track.attached`), and the
image box of a model at a pose (the segmenters' prompt and anchor)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def project(K: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates (u, v) of camera-frame points ``p`` (N, 3, z > 0), intrinsics ``K`` (3, 3)."""
    z = p[:, 2]
    return np.column_stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]])


def depth_under(
    p: np.ndarray, depth: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The measured depth at the nearest pixel under each camera-frame point.

    Parameters
    ----------
    p : ndarray
        (N, 3) points in the camera frame, metres.
    depth : ndarray
        (H, W) depth image, metres, 0 = no data.
    K : ndarray
        (3, 3) intrinsics.

    Returns
    -------
    ui, vi : ndarray
        (N,) int64 pixel column and row (-1 for points not in front of the camera).
    zm : ndarray
        (N,) measured depth, metres (0 outside the image or with no data).
    inside : ndarray
        (N,) bool, points in front of the camera that project into the image.
    """
    H, W = depth.shape
    N = len(p)
    front = p[:, 2] > 1e-3
    uv = np.full((N, 2), -1.0)
    uv[front] = project(K, p[front])
    ui = np.rint(uv[:, 0]).astype(np.int64)
    vi = np.rint(uv[:, 1]).astype(np.int64)
    inside = front & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    zm = np.zeros(N)
    zm[inside] = depth[vi[inside], ui[inside]]
    return ui, vi, zm, inside


def splat_depth(
    p: np.ndarray, K: np.ndarray, shape: tuple[int, int], radius_px: int
) -> tuple[np.ndarray, tuple[int, int]]:
    """A coarse depth image of a sparse point set (a view's visible surface points): at each pixel the
    mean depth of the points that project within ``radius_px`` pixels of it (within twice that where
    none does).

    Parameters
    ----------
    p : ndarray
        (N, 3) camera-frame points (z > 0), metres.
    K : ndarray
        (3, 3) intrinsics.
    shape : (int, int)
        (H, W) of the image the points project into.
    radius_px : int
        Half side of the square round each pixel, pixels (about the points' spacing in the image).

    Returns
    -------
    z : ndarray
        (h, w) depth over the bounding box of the points' squares, metres, ``inf`` where no point reaches.
    origin : (int, int)
        (row, column) of ``z[0, 0]`` in the image.
    """
    H, W = shape
    if len(p) == 0:
        return np.full((0, 0), np.inf), (0, 0)
    uv = np.rint(project(K, p)).astype(np.int64)
    r = int(radius_px)
    c0, r0 = max(int(uv[:, 0].min()) - 2 * r, 0), max(int(uv[:, 1].min()) - 2 * r, 0)
    c1, r1 = min(int(uv[:, 0].max()) + 2 * r + 1, W), min(int(uv[:, 1].max()) + 2 * r + 1, H)
    if c1 <= c0 or r1 <= r0:
        return np.full((0, 0), np.inf), (0, 0)
    keep = (uv[:, 0] >= c0) & (uv[:, 0] < c1) & (uv[:, 1] >= r0) & (uv[:, 1] < r1)
    idx = (uv[keep, 1] - r0) * (c1 - c0) + (uv[keep, 0] - c0)
    n_px = (r1 - r0) * (c1 - c0)
    zsum = np.bincount(idx, weights=p[keep, 2], minlength=n_px).reshape(r1 - r0, c1 - c0)
    count = np.bincount(idx, minlength=n_px).reshape(r1 - r0, c1 - c0).astype(np.float64)
    z = np.full(zsum.shape, np.inf)
    # box sums (separable filters); the near square wins where it has points
    for size in (4 * r + 1, 2 * r + 1):
        s_ = ndimage.uniform_filter(zsum, size=size, mode="constant")
        c_ = ndimage.uniform_filter(count, size=size, mode="constant")
        has = c_ > 0.5 / size**2
        z[has] = s_[has] / c_[has]
    return z, (r0, c0)


def projected_box(
    vertices: np.ndarray, T_C_M: np.ndarray, K: np.ndarray, width: int, height: int, margin_px: float = 0.0
) -> np.ndarray | None:
    """Image box (x0, y0, x1, y1) of the model's bounding-box corners at pose T_C_M; None if not in front."""
    lo, hi = vertices.min(0), vertices.max(0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    p = corners @ T_C_M[:3, :3].T + T_C_M[:3, 3]
    if np.any(p[:, 2] <= 1e-3):
        return None
    uv = (p @ K.T)[:, :2] / p[:, 2:3]
    x0, y0 = uv.min(0) - margin_px
    x1, y1 = uv.max(0) + margin_px
    x0, x1 = np.clip([x0, x1], 0, width - 1)
    y0, y1 = np.clip([y0, y1], 0, height - 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return np.array([x0, y0, x1, y1], float)
