"""Compounding: 820x616 uint8 frames into a 0.5 mm grid (nearest voxel, mean), OpenCL vs numpy; hole filling.

Frames sweep linearly (0.25 mm steps, a slow tilt) with 0.08 mm pixels, as a linear probe does. Both backends
compound the same frames in the same run; ``ratio`` = OpenCL frames/s over numpy frames/s. The numpy
reference is the vectorised bincount path of :mod:`mlrecon.compound.accumulate` (no Python loop over pixels).
Hole filling is timed on a cube with every third slice known (two thirds holes), for the paper's
gradient-aware fill and for PLUS's STICK: OpenCL on the full cube, numpy on a cube of half the side.

Options: ``frames=N`` (default 200, quick 40), ``fill_size=N`` cube side (default 300, quick 96).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from mlrecon.compound.grid import grid_from_frames
from mlrecon.compound.holefill import fill_holes
from mlrecon.compound.plus_config import HoleFillingElement
from mlrecon.compound.reconstruct import Reconstructor, Settings
from mlrecon.geometry.transforms import make_T, so3_exp


def _sweep(n: int, h: int = 616, w: int = 820) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    base = (rng.random((h, w)) * 200).astype(np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    frames = np.empty((n, h, w), np.uint8)
    T = np.empty((n, 4, 4))
    px = 0.08  # mm per pixel
    S = np.diag([px, px, 1.0])
    for i in range(n):
        blob = (60 * np.exp(-((xx - 400 - 2 * i) ** 2 + (yy - 300) ** 2) / 8000.0)).astype(np.uint8)
        frames[i] = base + blob
        R = so3_exp(np.array([0.002 * i, 0.0, 0.001 * i]))
        # image plane x/y, sweep along z: 0.25 mm per frame
        T[i] = make_T(R @ S, np.array([0.0, 0.0, 0.25 * i]))
    return frames, T


def _fps(backend: str, frames: np.ndarray, T: np.ndarray, batch: int) -> tuple[float, np.ndarray]:
    grid = grid_from_frames(T, frames.shape[2], frames.shape[1], np.full(3, 0.5))
    rec = Reconstructor(
        grid, frames.shape[1:], Settings(interpolation="nearest", compounding="mean"), backend=backend
    )
    # warm-up (kernel build, first allocation) on one frame into a throw-away reconstructor
    warm = Reconstructor(grid, frames.shape[1:], Settings(), backend=backend)
    warm.add_frames(frames[:1], T[:1])
    warm.snapshot()
    t0 = time.perf_counter()
    for s in range(0, len(frames), batch):
        rec.add_frames(frames[s : s + batch], T[s : s + batch])
    vol, _ = rec.snapshot()  # includes the device->host read back
    dt = time.perf_counter() - t0
    return len(frames) / dt, vol


def _holes_cube(n: int) -> tuple[np.ndarray, np.ndarray]:
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    r = np.sqrt((x - n / 2) ** 2 + (y - n / 2) ** 2 + (z - n / 2) ** 2)
    vol = np.where(r < n / 3, 180, 40).astype(np.uint8)
    known = np.zeros_like(vol, bool)
    known[::3] = True
    return np.where(known, vol, 0).astype(np.uint8), known.astype(np.uint16)


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick"))
    n = int(options.get("frames", 40 if quick else 200))
    side = int(options.get("fill_size", 96 if quick else 300))
    frames, T = _sweep(n)
    out: dict[str, Any] = {"frames": n, "frame_size": [820, 616], "spacing_mm": 0.5}
    fps_np, v_np = _fps("numpy", frames, T, 16)
    out["frames_per_s_numpy"] = round(fps_np, 2)
    try:
        from mlrecon.compound.opencl_backend import device_name

        fps_cl, v_cl = _fps("opencl", frames, T, 16)
        out["frames_per_s_opencl"] = round(fps_cl, 2)
        out["ratio"] = round(fps_cl / fps_np, 2)
        out["opencl_device"] = device_name()
        out["opencl_equals_numpy"] = bool(np.array_equal(v_np, v_cl))
    except Exception as e:  # noqa: BLE001 - report a missing device, do not crash the bench
        out["opencl_error"] = f"{type(e).__name__}: {e}"
    out["volume_dims"] = list(v_np.shape[::-1])
    elements = (
        ("gradient_aware", HoleFillingElement(type="GRADIENT_AWARE", size=3)),
        ("stick", HoleFillingElement(type="STICK", stick_length_limit=5, number_of_sticks=1)),
    )
    # OpenCL on the full cube; the numpy reference on a cube of half the side (8x fewer voxels).
    for backend, n_side in (("opencl", side), ("numpy", side // 2)):
        if backend == "opencl" and "opencl_error" in out:
            continue
        vol, acc = _holes_cube(n_side)
        for name, el in elements:
            fill_holes(vol[:8], acc[:8], [el], backend=backend)  # warm-up / kernel build
            t0 = time.perf_counter()
            filled = fill_holes(vol, acc, [el], backend=backend)
            out[f"holefill_{name}_{backend}_{n_side}cube_s"] = round(time.perf_counter() - t0, 3)
            out[f"holefill_{name}_{backend}_filled_fraction"] = round(
                float(np.mean((filled > 0) | (acc > 0))), 4
            )
    return out
