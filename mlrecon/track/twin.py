"""Tell a pose from its near-symmetric twin by the pixels where the two differ.

Every linear probe is nearly symmetric under a turn of 180 degrees about its long axis (z of {P}); only
small parts (an orientation ridge or notch, a coloured marker, the cable exit) differ. A whole-image score
(IoU, depth agreement) then rates a pose and its twin within a percent of each other, and noise decides.
:func:`twin_costs` looks only at the pixels where the two renderings differ (silhouette, depth or colour)
and compares each rendering with the observation there, so the asymmetric parts decide.
"""

from __future__ import annotations

import numpy as np

from mlrecon.render.mesh import Mesh
from mlrecon.render.rasterizer import RenderResult, render


def _pixel_costs(
    r: RenderResult,
    mask: np.ndarray,
    depth: np.ndarray,
    color: np.ndarray | None,
    gain: float,
    trunc_m: float,
    trunc_rgb: float,
) -> np.ndarray:
    """(H, W) cost in [0, 1] of one rendering against the observation: 1 where the silhouettes disagree,
    else the truncated depth error (where measured) averaged with the truncated colour error (where given)."""
    cost = np.where(r.mask != mask, 1.0, 0.0)
    both = r.mask & mask
    dz = np.where(depth > 0, np.minimum(np.abs(r.depth - depth), trunc_m) / trunc_m, 0.0)
    if color is not None:
        dc = np.abs(color.astype(np.float64) - gain * r.color.astype(np.float64)).sum(axis=-1)
        dz = 0.5 * dz + 0.5 * np.minimum(dc, trunc_rgb) / trunc_rgb
    return np.where(both, dz, cost)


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
        and left out.
    differ_m, differ_rgb : float
        Where both renderings cover a pixel, it counts as differing when their depths differ by more than
        ``differ_m`` metres or their colours by more than ``differ_rgb`` (sum of absolute RGB differences).
    trunc_m, trunc_rgb : float
        Truncation of the depth and colour errors.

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
    differ = ra.mask ^ rb.mask
    both = ra.mask & rb.mask
    dcol = np.abs(ra.color.astype(np.float64) - rb.color.astype(np.float64)).sum(axis=-1)
    differ |= both & ((np.abs(ra.depth - rb.depth) > differ_m) | (dcol > differ_rgb))
    for r in (ra, rb):
        differ &= ~(r.mask & (depth > 0) & (depth < r.depth - occlusion_m))
    n = int(differ.sum())
    if n == 0:
        return 0.0, 0.0, 0
    gain = 1.0
    if color is not None:
        seen = ra.mask & rb.mask & m & ~differ  # exposure from the pixels both renderings agree on
        if np.any(seen):
            ren = 0.5 * (ra.color[seen].astype(np.float64) + rb.color[seen])
            gain = float(color[seen].mean()) / max(float(ren.mean()), 1.0)
    ca = _pixel_costs(ra, m, depth, color, gain, trunc_m, trunc_rgb)[differ].mean()
    cb = _pixel_costs(rb, m, depth, color, gain, trunc_m, trunc_rgb)[differ].mean()
    return float(ca), float(cb), n
