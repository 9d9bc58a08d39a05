"""The reconstructor: posed frames in, a volume (and its coverage) out; batch or incremental.

:class:`Reconstructor` owns the grid, the pixel mask and the accumulation state of one backend (numpy
reference or OpenCL). ``add_frames`` may be called any number of times (incremental / live use: the volume
grows frame by frame and ``snapshot()`` returns the current volume without disturbing the state);
``finish()`` applies hole filling and returns the final volume.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from mlrecon.compound import accumulate, hits
from mlrecon.compound.grid import Grid, check_memory, fixed_point_matrix
from mlrecon.compound.holefill import fill_holes
from mlrecon.compound.masks import clip_mask, fan_mask
from mlrecon.compound.plus_config import HoleFillingElement
from mlrecon.errors import UserError

DEFAULT_MAX_BYTES = 4 << 30


@dataclasses.dataclass
class Settings:
    """How to compound (units of the reference frame for lengths, pixels for image-space settings).

    Attributes
    ----------
    interpolation : {"nearest", "linear"}
    compounding : {"latest", "mean", "maximum"}
    plus_arithmetic : bool
        Reproduce PLUS's arithmetic (order-dependent MEAN on the numpy backend only).
    plus_fixed_point : bool
        With ``plus_arithmetic``: PLUS's FULL optimization, 18.14 fixed-point positions and weights
        (otherwise PARTIAL/NONE: double precision).
    clip_origin, clip_size : (float, float) or None
        Clip rectangle, pixels.
    fan_angles_deg, fan_origin_px, fan_radius_start_px, fan_radius_stop_px :
        Fan mask (see :func:`masks.fan_mask`); disabled while both angles are 0.
    pixel_rejection_threshold : float or None
        Pixels darker than this are not pasted (PLUS's PixelRejectionThreshold).
    skip_unimaged : bool
        Do not paste the pixels below the deepest non-zero pixel of their column: no echo from there down
        means the beam carried nothing (a probe end lifted off a curved surface, air below the tissue),
        not dark tissue. Implemented for both backends as: such pixels set to 0, every other pixel raised
        to at least 1, and a rejection threshold of at least 1 (so a pasted anechoic pixel reads 1, not 0).
    hole_filling : list of HoleFillingElement
        Applied in order after the last frame (empty: no hole filling).
    max_bytes : int
        Refuse grids whose buffers would need more memory.
    """

    interpolation: str = "nearest"
    compounding: str = "mean"
    plus_arithmetic: bool = False
    plus_fixed_point: bool = True
    clip_origin: tuple[float, float] | None = None
    clip_size: tuple[float, float] | None = None
    fan_angles_deg: tuple[float, float] = (0.0, 0.0)
    fan_origin_px: tuple[float, float] = (0.0, 0.0)
    fan_radius_start_px: float = 0.0
    fan_radius_stop_px: float = 500.0
    pixel_rejection_threshold: float | None = None
    skip_unimaged: bool = False
    hole_filling: list[HoleFillingElement] = dataclasses.field(default_factory=list)
    max_bytes: int = DEFAULT_MAX_BYTES

    def validate(self) -> None:
        if self.interpolation not in ("nearest", "linear"):
            raise UserError(f"interpolation {self.interpolation!r} is not nearest or linear")
        if self.compounding not in ("latest", "mean", "maximum"):
            raise UserError(f"compounding mode {self.compounding!r} is not latest, mean or maximum")


def mark_unimaged(frames: np.ndarray) -> np.ndarray:
    """(N, H, W) frames with the pixels below the deepest non-zero pixel of each column set to 0 and all
    others raised to at least 1 (see :attr:`Settings.skip_unimaged`); rows run down the depth."""
    lit = np.asarray(frames) > 0
    imaged = np.flip(np.maximum.accumulate(np.flip(lit, axis=1), axis=1), axis=1)
    return np.where(imaged, np.maximum(frames, 1), 0).astype(frames.dtype)


class Reconstructor:
    """Accumulates frames into a fixed grid.

    Parameters
    ----------
    grid : Grid
    frame_shape : (H, W)
    settings : Settings
    dtype : numpy dtype of the frames (and of the output volume)
    backend : {"numpy", "opencl"}
    """

    def __init__(
        self,
        grid: Grid,
        frame_shape: tuple[int, int],
        settings: Settings,
        dtype: Any = np.uint8,
        backend: str = "numpy",
    ) -> None:
        settings.validate()
        if settings.skip_unimaged:
            thr = settings.pixel_rejection_threshold
            settings = dataclasses.replace(settings, pixel_rejection_threshold=max(1.0, thr or 0.0))
        self._plus_fixed = settings.plus_arithmetic and settings.plus_fixed_point
        self.grid = grid
        self.settings = settings
        self.height, self.width = int(frame_shape[0]), int(frame_shape[1])
        self.dtype = np.dtype(dtype)
        # value + weight/acc + hits, and a working copy for hole filling
        check_memory(grid, 2 * self.dtype.itemsize + 8 + 4 + 8, settings.max_bytes)
        mask = clip_mask(self.width, self.height, settings.clip_origin, settings.clip_size)
        mask &= fan_mask(
            self.width,
            self.height,
            settings.fan_angles_deg,
            settings.fan_origin_px,
            settings.fan_radius_start_px,
            settings.fan_radius_stop_px,
        )
        self.pixel_mask = mask
        self.pixel_index = np.flatnonzero(mask.ravel()).astype(np.int64)
        if self.pixel_index.size == 0:
            raise UserError("the clip rectangle and fan leave no pixel of the frame to paste")
        self.frames_added = 0
        self.frames_outside = 0
        self.backend = backend
        if backend == "opencl":
            if settings.plus_arithmetic and settings.compounding == "mean":
                raise UserError(
                    "PLUS's order-dependent MEAN arithmetic runs on the numpy backend only; "
                    "use --backend numpy with a PLUS configuration that compounds MEAN"
                )
            from mlrecon.compound.opencl_backend import OpenCLAccumulator

            self._cl: Any = OpenCLAccumulator(
                grid, (self.height, self.width), self.pixel_index, settings, self.dtype
            )
        elif backend == "numpy":
            self._acc = accumulate.Accumulator(
                grid.n_voxels,
                settings.compounding,
                plus_arithmetic=settings.plus_arithmetic,
                fixed_point=self._plus_fixed,
                dtype=self.dtype,
            )
        else:
            raise UserError(f"unknown backend {backend!r}; expected numpy or opencl")

    def index_matrices(self, T_ref_image: np.ndarray) -> np.ndarray:
        """(N, 3, 3) int64 fixed-point pixel-to-voxel-index matrices of frames posed by ``T_ref_image``."""
        T = np.asarray(T_ref_image, float).reshape(-1, 4, 4)
        M = np.einsum("ij,njk->nik", self.grid.index_from_reference(), T)
        fx = fixed_point_matrix(M, 14 if self._plus_fixed else 32)
        hits.check_fixed_range(fx, self.width, self.height)
        return fx

    def add_frames(self, frames: np.ndarray, T_ref_image: np.ndarray) -> int:
        """Paste (N, H, W) frames posed by (N, 4, 4) image-pixel-to-reference transforms.

        Returns
        -------
        int
            Number of pixel hits that landed in the grid.
        """
        frames = np.asarray(frames)
        if frames.ndim == 2:
            frames = frames[None]
        if frames.shape[1:] != (self.height, self.width):
            raise UserError(
                f"frame of {frames.shape[2]}x{frames.shape[1]} pixels, the reconstruction was set "
                f"up for {self.width}x{self.height}"
            )
        if frames.dtype != self.dtype:
            frames = frames.astype(self.dtype)
        if frames.shape[0] == 0:
            return 0
        if self.settings.skip_unimaged:
            frames = mark_unimaged(frames)
        fx = self.index_matrices(T_ref_image)
        self.frames_added += frames.shape[0]
        if self.backend == "opencl":
            return int(self._cl.add(frames, fx))
        pix = self.pixel_index
        total = 0
        batch: list[hits.Hits] = []
        for i in range(frames.shape[0]):
            idx = pix
            if self.settings.pixel_rejection_threshold is not None:
                idx = pix[frames[i].ravel()[pix] >= self.settings.pixel_rejection_threshold]
            if self.settings.interpolation == "nearest":
                h = hits.nearest_hits(frames[i : i + 1], fx[i : i + 1], idx, self.grid.dims)
            else:
                min_w = 0.125 if self.settings.compounding in ("latest", "maximum") else 0.0
                h = hits.linear_hits(
                    frames[i : i + 1],
                    fx[i : i + 1],
                    idx,
                    self.grid.dims,
                    min_weight=min_w,
                    plus_fixed=self._plus_fixed,
                )
            if len(h) == 0:
                self.frames_outside += 1
            batch.append(h)
            total += len(h)
        # One accumulation per batch (one bincount over all its hits, paste order kept).
        weights = [b.weight for b in batch]
        self._acc.add(
            hits.Hits(
                np.concatenate([b.voxel for b in batch]),
                np.concatenate([b.value for b in batch]),
                None if weights[0] is None else np.concatenate([w for w in weights if w is not None]),
            )
        )
        return total

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """Current (nz, ny, nx) volume and (nz, ny, nx) uint32 hit counts, before hole filling."""
        if self.backend == "opencl":
            values, known, count = self._cl.result()
        else:
            values, known = self._acc.result()
            count = self._acc.hits
        return values.reshape(self.grid.shape), count.reshape(self.grid.shape)

    def accumulation(self) -> np.ndarray:
        """(nz, ny, nx) accumulation buffer (weights; PLUS's uint16 buffer in PLUS arithmetic)."""
        if self.backend == "opencl":
            return self._cl.weights().reshape(self.grid.shape)
        w = self._acc.weight
        return w.reshape(self.grid.shape)

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """Final (nz, ny, nx) volume after hole filling and the (nz, ny, nx) uint32 coverage (hit counts).

        Hole filling runs on the reconstruction's backend: on OpenCL, STICK gives the numpy result bit for
        bit and the gradient-aware fill is within float rounding (at most one grey level); the other
        elements always run in numpy.

        Raises
        ------
        UserError
            If no pixel landed in the grid (never a silent empty volume).
        """
        values, count = self.snapshot()
        if not np.any(count):
            raise UserError(
                "no pixel of any frame landed in the output volume; the volume would be empty "
                "(check the poses, the calibration and the output extent)"
            )
        if self.settings.hole_filling:
            acc = self.accumulation()
            values = fill_holes(values, acc, self.settings.hole_filling, backend=self.backend)
        return values, count
