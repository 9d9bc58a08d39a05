"""Where each pasted pixel lands: nearest-voxel and trilinear hits, in exact 32.32 fixed point.

A *hit* is (voxel flat index, pixel value, weight). For nearest-voxel interpolation each pixel gives one
hit with weight 1; for linear interpolation (a trilinear splat) each pixel gives up to eight, one per corner
of the voxel cell it falls in, weighted by the trilinear weights. Hits come out in paste order: frame by
frame, pixel rows top to bottom, columns left to right, and for linear hits the corners in PLUS's order
(corner index 7 down to 0, where bit 2 is x, bit 1 y, bit 0 z). That order is what order-dependent
compounding (LATEST and PLUS's incremental MEAN) depends on.

The flat voxel index is ``(z * ny + y) * nx + x``, i.e. C order of a (nz, ny, nx) array.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mlrecon.compound.grid import FIXED_ONE, FIXED_SHIFT
from mlrecon.errors import UserError

_HALF = np.int64(1 << (FIXED_SHIFT - 1))
PLUS_FRAC_BITS = 14  # PLUS's ``fixed`` type: 18.14, round() = (i + 8192) >> 14


def _fixed_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """PLUS ``fixed`` multiplication of raw 18.14 values: ``(a * b + 2^13) >> 14``."""
    return (a * b + (1 << (PLUS_FRAC_BITS - 1))) >> PLUS_FRAC_BITS


_FRAC_MASK = np.int64(FIXED_ONE - 1)


@dataclasses.dataclass
class Hits:
    """Hits of a batch of frames, in paste order.

    Attributes
    ----------
    voxel : ndarray
        (K,) int64 flat voxel index.
    value : ndarray
        (K,) pixel value (the frames' dtype).
    weight : ndarray or None
        (K,) float64 trilinear weight in (0, 1]; None for nearest-voxel hits (weight 1).
    """

    voxel: np.ndarray
    value: np.ndarray
    weight: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.voxel.shape[0])


def check_fixed_range(fixed: np.ndarray, width: int, height: int) -> None:
    """Refuse matrices whose fixed-point products could overflow int64 (an absurd pose or grid)."""
    limit = 2.0**61
    f = np.abs(np.asarray(fixed, float))
    worst = f[..., 0] * width + f[..., 1] * height + f[..., 2]
    if np.any(worst > limit):
        raise UserError("a frame maps to voxel indices beyond 2^29; the pose or the grid is unreasonable")


def _positions(fixed: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(3, K) int64 fixed-point positions (+1/2 included) of pixels (u, v) under one frame's matrix."""
    return fixed[:, 0:1] * u[None, :] + fixed[:, 1:2] * v[None, :] + fixed[:, 2:3]


def nearest_hits(
    frames: np.ndarray, fixed: np.ndarray, pixel_index: np.ndarray, dims: tuple[int, int, int]
) -> Hits:
    """Nearest-voxel hits of a batch of frames.

    Parameters
    ----------
    frames : ndarray
        (N, H, W) pixel values.
    fixed : ndarray
        (N, 3, 3) int64 32.32 fixed-point pixel-to-index matrices (:func:`grid.fixed_point_matrix`).
    pixel_index : ndarray
        (P,) int64 flat indices ``v * W + u`` of the pixels to paste (clip and fan masks applied), ascending.
    dims : (nx, ny, nz)

    Returns
    -------
    Hits
        Pixels landing outside the grid are dropped.
    """
    n, h, w = frames.shape
    u = (pixel_index % w).astype(np.int64)
    v = (pixel_index // w).astype(np.int64)
    nx, ny, nz = dims
    vox_parts, val_parts = [], []
    flat_frames = frames.reshape(n, h * w)
    for i in range(n):
        p = _positions(fixed[i], u, v) >> FIXED_SHIFT
        ok = (p[0] >= 0) & (p[0] < nx) & (p[1] >= 0) & (p[1] < ny) & (p[2] >= 0) & (p[2] < nz)
        vox = (p[2] * ny + p[1]) * nx + p[0]
        vox_parts.append(vox[ok])
        val_parts.append(flat_frames[i, pixel_index[ok]])
    return Hits(np.concatenate(vox_parts), np.concatenate(val_parts))


def linear_hits(
    frames: np.ndarray,
    fixed: np.ndarray,
    pixel_index: np.ndarray,
    dims: tuple[int, int, int],
    *,
    min_weight: float = 0.0,
    plus_fixed: bool = False,
) -> Hits:
    """Trilinear-splat hits of a batch of frames (eight corners per pixel, zero weights dropped).

    A pixel is pasted only if its whole 2x2x2 cell lies in the grid (PLUS's bounds rule: the upper corner
    index is the floor plus one only where the fraction is non-zero). Corners whose weight is below
    ``min_weight`` are dropped too (PLUS uses 1/8 for LATEST and MAXIMUM compounding).

    With ``plus_fixed`` the weights are computed as PLUS's FULL optimization does, in its 18.14 fixed-point
    type (``fixed.h``): fractions in 1/16384, products ``(a * b + 8192) >> 14`` in PLUS's order; the
    matrices must then be quantised to 14 fraction bits (:func:`grid.fixed_point_matrix` with
    ``frac_bits=14``). The weights stay exact multiples of 1/16384.

    Returns
    -------
    Hits
        In paste order: pixel by pixel, corners 7..0 within a pixel.
    """
    n, h, w = frames.shape
    u = (pixel_index % w).astype(np.int64)
    v = (pixel_index // w).astype(np.int64)
    nx, ny, nz = dims
    flat_frames = frames.reshape(n, h * w)
    vox_parts, val_parts, w_parts = [], [], []
    for i in range(n):
        p = _positions(fixed[i], u, v) - _HALF
        base = p >> FIXED_SHIFT
        frac_fixed = p & _FRAC_MASK
        frac = frac_fixed.astype(np.float64) / FIXED_ONE
        upper = base + (frac_fixed != 0)
        ok = (base[0] >= 0) & (upper[0] < nx) & (base[1] >= 0) & (upper[1] < ny)
        ok &= (base[2] >= 0) & (upper[2] < nz)
        b = base[:, ok]
        f = frac[:, ok]
        r = 1.0 - f
        vals = flat_frames[i, pixel_index[ok]]
        if plus_fixed:
            f14 = frac_fixed[:, ok] >> (FIXED_SHIFT - PLUS_FRAC_BITS)
            r14 = (1 << PLUS_FRAC_BITS) - f14
        corner_vox = []
        corner_w = []
        for j in range(7, -1, -1):
            dx, dy, dz = (j >> 2) & 1, (j >> 1) & 1, j & 1
            if plus_fixed:
                # PLUS: fdx = x-weight * (y-weight * z-weight), each product rounded in 18.14 fixed point.
                wyz = _fixed_mul(f14[1] if dy else r14[1], f14[2] if dz else r14[2])
                w14 = _fixed_mul(f14[0] if dx else r14[0], wyz)
                corner_w.append(w14.astype(np.float64) / (1 << PLUS_FRAC_BITS))
            else:
                wx = f[0] if dx else r[0]
                wy = f[1] if dy else r[1]
                wz = f[2] if dz else r[2]
                corner_w.append(wx * (wy * wz))
            corner_vox.append(((b[2] + dz) * ny + (b[1] + dy)) * nx + (b[0] + dx))
        cw = np.stack(corner_w, axis=1)  # (K, 8) pixel-major, corners 7..0
        cv = np.stack(corner_vox, axis=1)
        keep = cw > 0 if min_weight <= 0 else cw >= min_weight
        vox_parts.append(cv[keep])
        w_parts.append(cw[keep])
        val_parts.append(np.broadcast_to(vals[:, None], cw.shape)[keep])
    return Hits(np.concatenate(vox_parts), np.concatenate(val_parts), np.concatenate(w_parts))
