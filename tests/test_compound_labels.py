"""Compounding truth label slices (mlrecon.compound.labels) and comparing label volumes per structure."""

from __future__ import annotations

import numpy as np

from mlrecon.compound.grid import grid_from_frames
from mlrecon.compound.labels import compound_labels
from mlrecon.eval.volume import evaluate_label_volumes
from mlrecon.geometry.transforms import make_T

PX = 0.0002  # m per pixel
H, W = 60, 80
STEP = 0.0008  # m between frames (wider than a voxel: the gaps need hole filling)


def _sweep(n: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Frames in the x-z plane sweeping along y through a sphere of radius 4 mm (label 2) in tissue."""
    T = np.stack(
        [
            make_T(np.array([[PX, 0, 0], [0, 0, 1.0], [0, PX, 0]]), np.array([0.0, i * STEP, 0.0]))
            for i in range(n)
        ]
    )
    v, u = np.mgrid[0:H, 0:W].astype(float)
    frames = np.ones((n, H, W), np.uint8)
    c = np.array([0.008, 0.012, 0.006])
    for i in range(n):
        p = np.stack([u * PX, np.full_like(u, i * STEP), v * PX], axis=-1)
        frames[i][np.sum((p - c) ** 2, axis=-1) <= 0.004**2] = 2
    return frames, T


def _truth(grid, c=(0.008, 0.012, 0.006)) -> np.ndarray:
    nz, ny, nx = grid.shape
    z, y, x = np.mgrid[0:nz, 0:ny, 0:nx].astype(float)
    o, s = np.asarray(grid.origin), np.asarray(grid.spacing)
    p = np.stack([o[0] + x * s[0], o[1] + y * s[1], o[2] + z * s[2]], axis=-1)
    t = np.ones(grid.shape, np.uint8)
    t[np.sum((p - np.asarray(c)) ** 2, axis=-1) <= 0.004**2] = 2
    return t


def test_true_poses_reproduce_the_structure() -> None:
    frames, T = _sweep()
    grid = grid_from_frames(T, W, H, np.full(3, 0.0005))
    lv = compound_labels(frames, T, grid, [2])
    truth = _truth(grid)
    (m,) = evaluate_label_volumes(lv.masks, lv.covered, truth, grid.spacing)
    assert m.name == "lesion" and m.dice > 0.9 and m.asd_mm < 0.3
    # the gaps between frames were filled: everything between the first and last frame is covered
    assert lv.covered[:, 2:-2, :].all()


def test_pose_error_shows_in_the_label_comparison() -> None:
    frames, T = _sweep()
    Ts = T.copy()
    Ts[:, 0, 3] += 0.0015  # every frame 1.5 mm off along x
    grid = grid_from_frames(np.concatenate([T, Ts]), W, H, np.full(3, 0.0005))
    ref = compound_labels(frames, T, grid, [2])
    est = compound_labels(frames, Ts, grid, [2])
    truth = _truth(grid)
    same = evaluate_label_volumes(
        ref.masks, ref.covered, truth, grid.spacing, reference=ref.masks, reference_covered=ref.covered
    )
    assert same[0].dice == 1.0 and same[0].asd_mm == 0.0
    (m,) = evaluate_label_volumes(
        est.masks, est.covered, truth, grid.spacing, reference=ref.masks, reference_covered=ref.covered
    )
    assert m.dice < 0.85
    assert 0.9 < m.hausdorff_mm < 2.2  # the 1.5 mm shift
    assert abs(m.size_error_mm[0]) < 1.0  # shifted, not resized
