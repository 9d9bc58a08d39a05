"""Output grid of a reconstruction: extent from the frames' clipped corners, pixel-to-voxel mapping, memory.

A reconstruction grid is axis-aligned in the reference frame: voxel ``(i, j, k)`` (x, y, z) has its centre at
``origin + (i, j, k) * spacing``. Frames map into it through ``T_ref_image`` (4x4, image pixel ``(u, v, 0,
1)``
to reference coordinates, so it includes the pixel size).

Extent rule (PLUS ``vtkPlusVolumeReconstructor::SetOutputExtentFromFrameList``): transform the four corners of
every frame's clip rectangle to the reference frame; the origin is the minimum corner coordinate (not snapped
to a multiple of the spacing), and the number of voxels along an axis is ``ceil((max - min) / spacing) + 1``.
The corner pixels are ``(x0, y0)`` and ``(min(W - 1, x0 + w), min(H - 1, y0 + h))`` for a clip rectangle at
``(x0, y0)`` of size ``(w, h)``, as PLUS writes them.

Pixel positions are turned into voxel indices in 32.32 fixed point (:func:`fixed_point_matrix`), the same
integer arithmetic in numpy and in the OpenCL kernels, so nearest-voxel results agree bit for bit.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mlrecon.errors import UserError

FIXED_SHIFT = 32
FIXED_ONE = 1 << FIXED_SHIFT


@dataclasses.dataclass(frozen=True)
class Grid:
    """An axis-aligned voxel grid in the reference frame.

    Attributes
    ----------
    origin : ndarray
        (3,) centre of voxel (0, 0, 0), reference units (metres in the pipeline, mm for PLUS data).
    spacing : ndarray
        (3,) voxel size along x, y, z, same units.
    dims : tuple of int
        (nx, ny, nz) voxel counts.
    """

    origin: np.ndarray
    spacing: np.ndarray
    dims: tuple[int, int, int]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape (nz, ny, nx) of the volume data."""
        return (self.dims[2], self.dims[1], self.dims[0])

    @property
    def n_voxels(self) -> int:
        return int(self.dims[0]) * int(self.dims[1]) * int(self.dims[2])

    def index_from_reference(self) -> np.ndarray:
        """(4, 4) matrix taking reference coordinates to continuous voxel indices (x, y, z)."""
        m = np.eye(4)
        m[:3, :3] = np.diag(1.0 / np.asarray(self.spacing, float))
        m[:3, 3] = -np.asarray(self.origin, float) / np.asarray(self.spacing, float)
        return m


def clip_corners(
    width: int,
    height: int,
    clip_origin: tuple[int, int] | None = None,
    clip_size: tuple[int, int] | None = None,
) -> np.ndarray:
    """The four clip-rectangle corner pixels of a frame, PLUS style.

    Parameters
    ----------
    width, height : int
        Frame size, pixels.
    clip_origin, clip_size : (int, int), optional
        Clip rectangle (x, y) origin and (w, h) size, pixels; both needed and positive for clipping.

    Returns
    -------
    ndarray
        (4, 4) homogeneous pixel coordinates (u, v, 0, 1) as rows.
    """
    x0, x1, y0, y1 = 0.0, float(width - 1), 0.0, float(height - 1)
    if clip_origin is not None and clip_size is not None and clip_size[0] > 0 and clip_size[1] > 0:
        x0 = max(x0, float(clip_origin[0]))
        x1 = min(x1, float(clip_origin[0] + clip_size[0]))
        y0 = max(y0, float(clip_origin[1]))
        y1 = min(y1, float(clip_origin[1] + clip_size[1]))
    return np.array([[x0, y0, 0, 1], [x0, y1, 0, 1], [x1, y0, 0, 1], [x1, y1, 0, 1]], float)


def grid_from_frames(
    T_ref_image: np.ndarray,
    width: int,
    height: int,
    spacing: np.ndarray,
    *,
    clip_origin: tuple[int, int] | None = None,
    clip_size: tuple[int, int] | None = None,
    max_extent: float | None = None,
) -> Grid:
    """The grid enclosing all frames' clipped corners (PLUS's automatic output extent).

    Parameters
    ----------
    T_ref_image : ndarray
        (N, 4, 4) image-pixel-to-reference transforms of the frames that will be pasted.
    width, height : int
        Frame size, pixels.
    spacing : ndarray
        (3,) output voxel size.
    clip_origin, clip_size : optional
        Clip rectangle, pixels.
    max_extent : float, optional
        Largest allowed side length of the bounding box (same units as the reference frame); a pose that
        throws a frame far away then raises :class:`UserError` instead of allocating a huge volume.
    """
    T = np.asarray(T_ref_image, float).reshape(-1, 4, 4)
    if T.shape[0] == 0:
        raise UserError("no frame with a valid pose to reconstruct; the output volume would be empty")
    spacing = np.asarray(spacing, float).reshape(3)
    if not np.all(spacing > 0):
        raise UserError(f"output spacing must be positive, got {spacing.tolist()}")
    corners = clip_corners(width, height, clip_origin, clip_size)
    pts = np.einsum("nij,kj->nki", T, corners)[..., :3].reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        raise UserError("a frame pose is not finite (NaN or infinity in the image-to-reference transform)")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if max_extent is not None and float(np.max(hi - lo)) > max_extent:
        raise UserError(
            f"the frames span {np.round(hi - lo, 4).tolist()} (reference units), more than the allowed "
            f"{max_extent}; a pose probably throws a frame far outside the scanned region"
        )
    # PLUS's source says ceil(); its reference volumes (PlusLibData) were made with round-half-up, which is
    # what we match (see docs/compounding.md).
    ext = [int(math.floor((hi[a] - lo[a]) / spacing[a] + 0.5)) for a in range(3)]
    return Grid(origin=lo, spacing=spacing, dims=(ext[0] + 1, ext[1] + 1, ext[2] + 1))


def grid_from_extent(origin: np.ndarray, spacing: np.ndarray, extent: tuple[int, ...]) -> Grid:
    """A grid from a PLUS ``OutputOrigin`` / ``OutputSpacing`` / ``OutputExtent`` (x0 x1 y0 y1 z0 z1)."""
    e = [int(v) for v in extent]
    if len(e) != 6 or e[1] < e[0] or e[3] < e[2] or e[5] < e[4]:
        raise UserError(f"OutputExtent must be six integers x0 x1 y0 y1 z0 z1 with x0 <= x1 ..., got {e}")
    spacing = np.asarray(spacing, float).reshape(3)
    origin = np.asarray(origin, float).reshape(3) + np.array([e[0], e[2], e[4]]) * spacing
    return Grid(origin=origin, spacing=spacing, dims=(e[1] - e[0] + 1, e[3] - e[2] + 1, e[5] - e[4] + 1))


def estimate_bytes(grid: Grid, bytes_per_voxel: int) -> int:
    """Bytes of ``bytes_per_voxel`` buffers over ``grid`` (value, accumulators, coverage together)."""
    return grid.n_voxels * int(bytes_per_voxel)


def check_memory(grid: Grid, bytes_per_voxel: int, limit_bytes: int) -> None:
    """Refuse a grid whose buffers would exceed ``limit_bytes``, with one sentence naming the sizes."""
    need = estimate_bytes(grid, bytes_per_voxel)
    if need > limit_bytes:
        raise UserError(
            f"the output volume of {grid.dims[0]}x{grid.dims[1]}x{grid.dims[2]} voxels needs about "
            f"{need / 2**20:.0f} MiB, over the limit of {limit_bytes / 2**20:.0f} MiB; increase the spacing, "
            "give a smaller extent, or raise the memory limit"
        )


def fixed_point_matrix(T_index_pixel: np.ndarray, frac_bits: int = FIXED_SHIFT) -> np.ndarray:
    """Convert a pixel-to-voxel-index matrix to 32.32 fixed point.

    Parameters
    ----------
    T_index_pixel : ndarray
        (4, 4) (or (N, 4, 4)) mapping pixel (u, v, 0, 1) to continuous voxel index (x, y, z, 1).
    frac_bits : int
        Precision the entries are rounded to before conversion (32: full; 16: PLUS's ``fixed`` type, used
        to reproduce PLUS's FULL optimization voxel assignment).

    Returns
    -------
    ndarray
        (3, 3) (or (N, 3, 3)) int64: columns are the u step, the v step and the offset, rows x, y, z, each
        ``value * 2**32`` rounded to ``frac_bits``. The offset then gets +1/2, so ``pos >> 32`` is the nearest
        voxel (``floor(p + 1/2)``, PLUS's rounding) and ``(pos - 2**31) >> 32`` the floor.
    """
    M = np.asarray(T_index_pixel, float)
    cols = np.stack([M[..., :3, 0], M[..., :3, 1], M[..., :3, 3]], axis=-1)
    if np.any(np.abs(cols) > 2.0**30):
        raise UserError("a frame maps to voxel indices beyond 2^30; the pose or grid is unreasonable")
    q = np.round(cols * float(1 << frac_bits)).astype(np.int64) << (FIXED_SHIFT - frac_bits)
    q[..., 2] += 1 << (FIXED_SHIFT - 1)
    return q
