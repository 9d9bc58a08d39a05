"""Compounding: 820x616 uint8 frames into a 0.5 mm grid (nearest voxel, mean), OpenCL vs numpy; hole filling.

Frames sweep linearly (0.25 mm steps, a slow tilt) with 0.08 mm pixels, as a linear probe does. Both backends
compound the same frames in the same run; ``ratio`` = OpenCL frames/s over numpy frames/s. The numpy
reference is the vectorised bincount path of :mod:`mlrecon.compound.accumulate` (no Python loop over pixels).
Hole filling is timed on a volume made as a freehand sweep makes it (:func:`_swept_volume`): a ``side``^3
grid of 1-voxel spacing into which our own reconstructor pastes ``2 side / 3`` frames of ``1.8 side x 1.5
side`` pixels (0.5 voxel per pixel, a 0.9 x 0.75 side cross-section), advancing 1.35 voxels per frame along z
with a slow wobble (up to 0.25 rad about x, 0.2 about y) and drift; the phantom is a sphere (190) in
tissue (70) with texture and noise. At side 300 that leaves 54 % of the voxels empty: 16 % of them within one
voxel of data (the gaps between frames), 19 % within 3, the rest far outside the swept slab. Timed for
the paper's gradient-aware fill (Size 3) and PLUS's STICK (limit 5, 1 stick): OpenCL at ``side``, numpy
at half the side. Wall and process CPU seconds (all threads, pocl's included) are reported: on a loaded
machine the wall time mostly measures the load.

Options: ``frames=N`` (default 200, quick 40), ``fill_size=N`` volume side (default 300, quick 96).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from mlrecon.compound.grid import Grid, grid_from_frames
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


def _fps(backend: str, frames: np.ndarray, T: np.ndarray, batch: int) -> tuple[float, float, np.ndarray]:
    grid = grid_from_frames(T, frames.shape[2], frames.shape[1], np.full(3, 0.5))
    rec = Reconstructor(
        grid, frames.shape[1:], Settings(interpolation="nearest", compounding="mean"), backend=backend
    )
    # warm-up (kernel build, first allocation) on one frame into a throw-away reconstructor
    warm = Reconstructor(grid, frames.shape[1:], Settings(), backend=backend)
    warm.add_frames(frames[:1], T[:1])
    warm.snapshot()
    t0, c0 = time.perf_counter(), time.process_time()
    for s in range(0, len(frames), batch):
        rec.add_frames(frames[s : s + batch], T[s : s + batch])
    vol, _ = rec.snapshot()  # includes the device->host read back
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    return len(frames) / dt, len(frames) / dc, vol


def _swept_volume(side: int, backend: str) -> tuple[np.ndarray, np.ndarray]:
    """(side^3 uint8 volume, uint16 hit counts) of a simulated freehand sweep (see the module docstring)."""
    n_frames = (2 * side) // 3
    w, h = int(1.8 * side), int(1.5 * side)
    rng = np.random.default_rng(1)
    grid = Grid(np.zeros(3), np.ones(3), (side, side, side))
    rec = Reconstructor(grid, (h, w), Settings(interpolation="nearest", compounding="mean"), backend=backend)
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    pix = np.stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)])
    c = side / 2
    for k in range(n_frames):
        t = k / max(1, n_frames - 1)
        R = so3_exp(np.array([0.25 * np.sin(6 * t), 0.2 * np.cos(5 * t), 0.1 * np.sin(3 * t)]))
        T = make_T(R @ np.diag([0.5, 0.5, 1.0]), np.zeros(3))
        centre = np.array(
            [c + 0.1 * side * np.sin(4 * t), c + 0.05 * side * np.cos(3 * t), side * (0.05 + 0.9 * t)]
        )
        T[:3, 3] = centre - T[:3, :3] @ np.array([w / 2, h / 2, 0.0])
        p = T[:3, :3] @ pix + T[:3, 3:4]
        r = np.linalg.norm(p - c, axis=0)
        img = np.where(r < 0.25 * side, 190, 70) + 20 * np.sin(p[0] / 7) + rng.normal(0, 8, r.size)
        rec.add_frames(np.clip(img, 1, 255).astype(np.uint8).reshape(1, h, w), T[None])
    vol, count = rec.snapshot()
    return vol, np.minimum(count, 65535).astype(np.uint16)


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick"))
    n = int(options.get("frames", 40 if quick else 200))
    side = int(options.get("fill_size", 96 if quick else 300))
    frames, T = _sweep(n)
    out: dict[str, Any] = {"frames": n, "frame_size": [820, 616], "spacing_mm": 0.5}
    fps_np, cpu_np, v_np = _fps("numpy", frames, T, 16)
    out["frames_per_s_numpy"] = round(fps_np, 2)
    out["frames_per_cpu_s_numpy"] = round(cpu_np, 2)
    try:
        from mlrecon.compound.opencl_backend import device_name

        fps_cl, cpu_cl, v_cl = _fps("opencl", frames, T, 16)
        out["frames_per_s_opencl"] = round(fps_cl, 2)
        out["frames_per_cpu_s_opencl"] = round(cpu_cl, 2)
        out["ratio"] = round(fps_cl / fps_np, 2)
        out["ratio_cpu"] = round(cpu_cl / cpu_np, 2)
        out["opencl_device"] = device_name()
        out["opencl_equals_numpy"] = bool(np.array_equal(v_np, v_cl))
    except Exception as e:  # noqa: BLE001 - report a missing device, do not crash the bench
        out["opencl_error"] = f"{type(e).__name__}: {e}"
    out["volume_dims"] = list(v_np.shape[::-1])
    elements = (
        ("gradient_aware", HoleFillingElement(type="GRADIENT_AWARE", size=3)),
        ("stick", HoleFillingElement(type="STICK", stick_length_limit=5, number_of_sticks=1)),
    )
    # OpenCL at the full side; the numpy reference at half the side (8x fewer voxels).
    for backend, n_side in (("opencl", side), ("numpy", side // 2)):
        if backend == "opencl" and "opencl_error" in out:
            continue
        vol, acc = _swept_volume(n_side, "numpy" if "opencl_error" in out else "opencl")
        out[f"holefill_{backend}_volume_empty_fraction"] = round(float(np.mean(acc == 0)), 4)
        for name, el in elements:
            fill_holes(vol[:8], acc[:8], [el], backend=backend)  # warm-up / kernel build
            t0, c0 = time.perf_counter(), time.process_time()
            filled = fill_holes(vol, acc, [el], backend=backend)
            out[f"holefill_{name}_{backend}_{n_side}cube_s"] = round(time.perf_counter() - t0, 3)
            out[f"holefill_{name}_{backend}_{n_side}cube_cpu_s"] = round(time.process_time() - c0, 3)
            out[f"holefill_{name}_{backend}_filled_fraction"] = round(
                float(np.mean((filled > 0) | (acc > 0))), 4
            )
    return out
