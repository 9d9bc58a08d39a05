"""The paper's divergence detector (paper.md, section 1), as functions on arrays.

The visual centroid is the mean of the back-projected masked depth pixels,
``c_vis = mean over valid (u, v) of D(u, v) K^-1 [u v 1]^T``, valid meaning inside the mask with
``D_min <= D <= D_max``. The tracked centroid ``c_trk`` comes from the tracked pose at the same time.
Divergence when ``||c_vis - c_trk|| > eps = (||d_M|| / 2) * eta + delta_0``.

Choice of model centroid: ``c_vis`` is the mean of the *visible* surface, which sits nearer the camera than
the model's bounding-box centre. :func:`tracked_centroid_visible` therefore computes ``c_trk`` the same way
as ``c_vis`` from the model's own depth rendered at the tracked pose (the same pixels grid, the same depth
window), which removes that bias; :func:`tracked_centroid_bbox` is the paper's literal bounding-box centre,
used as the fallback where the rendering sees nothing (a pose out of view).
"""

from __future__ import annotations

import dataclasses

import numpy as np


def backproject_mask(
    mask: np.ndarray, depth: np.ndarray, K: np.ndarray, d_min: float, d_max: float, stride: int = 1
) -> np.ndarray:
    """Camera-frame points of the valid masked depth pixels.

    Parameters
    ----------
    mask : ndarray
        (H, W) bool or uint8 (non-zero = inside).
    depth : ndarray
        (H, W) float depth, metres, 0 = no data.
    K : ndarray
        (3, 3) intrinsics, pixels.
    d_min, d_max : float
        Valid depth window, metres (inclusive).
    stride : int
        Take every ``stride``-th row and column (1 = every pixel).

    Returns
    -------
    ndarray
        (N, 3) points in the camera frame, metres.
    """
    m = np.asarray(mask)[::stride, ::stride] != 0
    d = np.asarray(depth, np.float64)[::stride, ::stride]
    valid = m & (d >= d_min) & (d <= d_max)
    vi, ui = np.nonzero(valid)
    us = ui.astype(np.float64) * stride
    vs = vi.astype(np.float64) * stride
    z = d[valid]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.column_stack([(us - cx) / fx * z, (vs - cy) / fy * z, z])


def visual_centroid(
    mask: np.ndarray, depth: np.ndarray, K: np.ndarray, d_min: float, d_max: float, min_pixels: int = 20
) -> tuple[np.ndarray | None, int]:
    """The paper's ``c_vis``.

    Returns
    -------
    centroid : ndarray or None
        (3,) camera-frame mean of the valid masked back-projected pixels, metres; None if fewer than
        ``min_pixels`` pixels are valid.
    n : int
        Number of valid pixels.
    """
    P = backproject_mask(mask, depth, K, d_min, d_max)
    if len(P) < min_pixels:
        return None, len(P)
    return P.mean(axis=0), len(P)


def divergence_threshold(bbox_dims: np.ndarray, eta: float = 0.8, delta_0: float = 0.030) -> float:
    """``eps = (||d_M|| / 2) * eta + delta_0`` in metres, ``d_M`` the (3,) bounding-box extents, metres."""
    return float(np.linalg.norm(np.asarray(bbox_dims, float)) / 2.0 * eta + delta_0)


def tracked_centroid_bbox(T_C_M: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """The model's bounding-box centre (model frame) mapped into the camera by ``T_C_M``, (3,)."""
    c = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    return np.asarray(T_C_M[:3, :3] @ c + T_C_M[:3, 3], float)


def tracked_centroid_visible(
    rendered_depth: np.ndarray, K: np.ndarray, d_min: float, d_max: float, min_pixels: int = 20
) -> np.ndarray | None:
    """``c_trk`` as the mean of the model's visible surface: the same computation as ``c_vis`` on the depth
    rendered from the model at the tracked pose (mask = rendered depth > 0). None if under ``min_pixels``."""
    c, _ = visual_centroid(rendered_depth > 0, rendered_depth, K, d_min, d_max, min_pixels)
    return c


@dataclasses.dataclass
class Verdict:
    """The outcome of one check. ``diverged`` only where ``valid``; centroids NaN where unknown."""

    visual: np.ndarray
    tracked: np.ndarray
    distance_m: float
    threshold_m: float
    diverged: bool
    valid: bool
    reason: str


def check(c_vis: np.ndarray | None, c_trk: np.ndarray | None, threshold_m: float) -> Verdict:
    """Compare the two centroids.

    ``c_vis`` None (probe not visible): not valid, not diverged. ``c_trk`` None (the tracker has no pose)
    with the probe visible: diverged, so that the tracker is (re-)initialised. Otherwise diverged when the
    distance exceeds ``threshold_m``.
    """
    nan3 = np.full(3, np.nan)
    if c_vis is None:
        return Verdict(
            nan3,
            nan3 if c_trk is None else c_trk,
            float("nan"),
            threshold_m,
            False,
            False,
            "probe not visible in the mask and depth",
        )
    if c_trk is None:
        return Verdict(c_vis, nan3, float("nan"), threshold_m, True, True, "tracker has no pose")
    d = float(np.linalg.norm(c_vis - c_trk))
    div = d > threshold_m
    return Verdict(c_vis, c_trk, d, threshold_m, div, True, "centroids disagree" if div else "consistent")
