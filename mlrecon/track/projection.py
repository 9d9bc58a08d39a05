"""Pinhole projection of camera-frame points and the measured depth under them, shared by the tracker's
depth term (:mod:`mlrecon.track.icg`) and the attached surface (:mod:`mlrecon.track.attached`)."""

from __future__ import annotations

import numpy as np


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
