"""Reconstruct a PLUS sequence file (``.igs.mha`` / ``.seq.nrrd``) the way PLUS's VolumeReconstructor does.

Frames come from the sequence (oriented to PLUS's MF orientation: an ``U*`` orientation flips columns, a
``*N`` orientation flips rows); ImageToReference per frame is chained from the configuration's
``CoordinateDefinitions`` and the sequence's per-frame transforms (:func:`plus_config.image_to_reference`);
frames whose chain is invalid or whose ``ImageStatus`` is not OK are skipped and counted. Everything is in mm
until the result is turned into an SI :class:`~mlrecon.runtime.messages.Volume`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mlrecon.compound.grid import Grid, grid_from_extent, grid_from_frames
from mlrecon.compound.plus_config import PlusReconConfig, image_to_reference, read_recon_config
from mlrecon.compound.reconstruct import Reconstructor, Settings
from mlrecon.errors import UserError
from mlrecon.runtime.messages import Volume

MM = 1e-3


@dataclasses.dataclass
class Result:
    """A reconstruction's volume (SI), coverage (hit counts) and what happened."""

    volume: Volume
    coverage: np.ndarray
    frames_total: int
    frames_used: int
    frames_skipped: int
    warnings: list[str]
    backend: str = "numpy"


def settings_from_config(cfg: PlusReconConfig, *, plus_arithmetic: bool = True) -> Settings:
    """Map a PLUS VolumeReconstruction config to :class:`Settings` (image-space values are pixels)."""
    return Settings(
        interpolation=cfg.interpolation,
        compounding=cfg.compounding,
        plus_arithmetic=plus_arithmetic,
        plus_fixed_point=cfg.optimization == "FULL",
        clip_origin=cfg.clip_origin,
        clip_size=cfg.clip_size,
        fan_angles_deg=cfg.fan_angles_deg,
        fan_origin_px=cfg.fan_origin_px,
        fan_radius_start_px=cfg.fan_radius_start_px,
        fan_radius_stop_px=cfg.fan_radius_stop_px,
        pixel_rejection_threshold=cfg.pixel_rejection_threshold,
        hole_filling=list(cfg.hole_filling) if cfg.fill_holes else [],
    )


def oriented_frames(images: np.ndarray, orientation: str) -> np.ndarray:
    """(N, H, W) frames in MF orientation (PLUS converts on reading; MF/MFA need nothing)."""
    o = (orientation or "MF").upper()
    out = images
    if o.startswith("U"):
        out = out[:, :, ::-1]
    if len(o) > 1 and o[1] == "N":
        out = out[:, ::-1, :]
    return np.ascontiguousarray(out)


def reconstruct_sequence(
    sequence_path: str | Path,
    config: PlusReconConfig | str | Path,
    *,
    backend: str = "numpy",
    spacing_override_mm: np.ndarray | None = None,
    max_bytes: int | None = None,
    allow_fallback: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Result:
    """Reconstruct a PLUS sequence with a PLUS configuration.

    Parameters
    ----------
    sequence_path : path
        PLUS sequence file with images and per-frame transforms.
    config : PlusReconConfig or path
        The configuration (or its XML file).
    backend : {"numpy", "opencl"}
        OpenCL needs a compounding that does not depend on PLUS's order-dependent MEAN arithmetic; with
        ``opencl`` and MEAN, the exact mean is computed instead (PLUS's truncating incremental mean is darker
        by about (hits + 1) / 4 grey levels; see docs/compounding.md).
    allow_fallback : bool
        Use numpy where OpenCL cannot compound the frames' type (float32) instead of refusing.
    progress : callable, optional
        ``progress(done, total)`` after each frame.
    """
    from mlrecon.io.plus_sequence import read_sequence

    cfg = config if isinstance(config, PlusReconConfig) else read_recon_config(config)
    seq = read_sequence(sequence_path)
    if seq.images.ndim != 3 or seq.images.shape[1] == 0:
        raise UserError(f"{sequence_path}: the sequence holds no 2-D image frames to reconstruct")
    n = len(seq)
    per_frame = {name: seq.transform(name) for name in seq.transform_names()}
    T, valid = image_to_reference(cfg, per_frame, n)
    valid &= seq.image_status
    use = np.zeros(n, bool)
    use[:: cfg.skip_interval] = True
    use &= valid
    if not np.any(use):
        raise UserError(
            f"{sequence_path}: no frame has a valid {cfg.image_frame}To{cfg.reference_frame} "
            "transform; nothing to reconstruct"
        )
    frames = oriented_frames(seq.images, seq.orientation)
    h, w = frames.shape[1:]
    spacing = cfg.output_spacing if spacing_override_mm is None else np.asarray(spacing_override_mm, float)
    grid: Grid
    if cfg.output_extent is not None:
        origin = cfg.output_origin if cfg.output_origin is not None else np.zeros(3)
        grid = grid_from_extent(origin, spacing, cfg.output_extent)
    else:
        grid = grid_from_frames(
            T[use],
            w,
            h,
            spacing,
            clip_origin=_int2(cfg.clip_origin),
            clip_size=_int2(cfg.clip_size),
            max_extent=5000.0,
        )
        if cfg.output_origin is not None:
            grid = Grid(origin=np.asarray(cfg.output_origin, float), spacing=grid.spacing, dims=grid.dims)
    if backend == "opencl" and frames.dtype not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        if not allow_fallback:
            raise UserError(
                f"{sequence_path}: the OpenCL backend compounds uint8/uint16 frames, not "
                f"{frames.dtype}; use --backend numpy"
            )
        backend = "numpy"
    plus_arith = not (backend == "opencl" and cfg.compounding == "mean")
    settings = settings_from_config(cfg, plus_arithmetic=plus_arith)
    if max_bytes is not None:
        settings.max_bytes = max_bytes
    rec = Reconstructor(grid, (h, w), settings, dtype=frames.dtype, backend=backend)
    used = np.flatnonzero(use)
    for k, i in enumerate(used):
        rec.add_frames(frames[i : i + 1], T[i : i + 1])
        if progress is not None:
            progress(k + 1, used.size)
    data, coverage = rec.finish()
    vol = Volume(
        data=data,
        spacing=grid.spacing * MM,
        origin=np.asarray(grid.origin) * MM,
        frame_id=cfg.reference_frame,
    )
    warnings = list(cfg.warnings)
    if cfg.unknown_attributes:
        warnings.append(
            "unknown VolumeReconstruction attributes ignored: " + ", ".join(cfg.unknown_attributes)
        )
    if not plus_arith:
        warnings.append("OpenCL computes the exact MEAN, not PLUS's truncating incremental mean")
    return Result(vol, coverage, n, int(use.sum()), int(n - use.sum()), warnings, backend)


def _int2(v: tuple[float, float] | None) -> tuple[int, int] | None:
    return None if v is None else (int(v[0]), int(v[1]))
