"""Compounding truth label slices: a label volume per pose set, free of any segmentation.

The simulator logs ``/truth/labels`` aligned pixel for pixel with ``/us/image``. Compounding those slices
with the estimated poses and with the true poses, and comparing the two label volumes structure by
structure, measures what the pose error alone does to the reconstruction (docs/compounding.md,
"Evaluation protocol").

Labels cannot be averaged, so each structure class is compounded as its own indicator image
(255 inside the class, 1 elsewhere: 0 stays "no data"): nearest-voxel bin filling, MEAN compounding, the
same hole filling as the intensity volume; a voxel belongs to the class where the compounded indicator is
at least 128 (a majority of the frames that reached it), and is covered where it was hit or filled within
``REACH_VOX`` voxels of a hit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from mlrecon.compound.grid import Grid
from mlrecon.compound.plus_config import HoleFillingElement
from mlrecon.compound.reconstruct import Reconstructor, Settings

INSIDE, OUTSIDE = 255, 1
REACH_VOX = 2  # hole-filled voxels farther from a pixel hit are not covered


@dataclasses.dataclass
class LabelVolume:
    """Per-class masks compounded from label slices.

    Attributes
    ----------
    masks : dict
        Class label -> (Z, Y, X) bool, voxels of the class.
    covered : ndarray
        (Z, Y, X) bool, voxels that got data (hit, or filled by hole filling).
    grid : Grid
    """

    masks: dict[int, np.ndarray]
    covered: np.ndarray
    grid: Grid


def compound_labels(
    label_frames: np.ndarray,
    T_ref_image: np.ndarray,
    grid: Grid,
    classes: Sequence[int],
    *,
    hole_filling: Sequence[HoleFillingElement] = (HoleFillingElement(type="GRADIENT_AWARE", size=9),),
    backend: str = "numpy",
) -> LabelVolume:
    """Compound label slices into per-class masks (module docstring).

    Parameters
    ----------
    label_frames : ndarray
        (N, H, W) uint8 label images (0 background, 1 tissue, 2 lesion, 3 vessel, ...).
    T_ref_image : ndarray
        (N, 4, 4) pixel (u, v, 0, 1) to reference-frame transforms of the frames to paste, metres.
    grid : Grid
        Output grid.
    classes : sequence of int
        Class labels to compound.
    hole_filling : sequence of HoleFillingElement
        Hole filling of each indicator volume (default: the pipeline's gradient-aware fill, Size 9).
    backend : {"numpy", "opencl"}

    Returns
    -------
    LabelVolume
    """
    frames = np.asarray(label_frames)
    T = np.asarray(T_ref_image, float).reshape(-1, 4, 4)
    h, w = frames.shape[1:]
    settings = Settings(interpolation="nearest", compounding="mean", hole_filling=list(hole_filling))
    masks: dict[int, np.ndarray] = {}
    covered: np.ndarray | None = None
    for cls in classes:
        r = Reconstructor(grid, (h, w), settings, dtype=np.uint8, backend=backend)
        for s in range(0, frames.shape[0], 16):
            ind = np.where(frames[s : s + 16] == cls, INSIDE, OUTSIDE).astype(np.uint8)
            r.add_frames(ind, T[s : s + 16])
        values, count = r.finish()
        masks[int(cls)] = values >= 128
        # as in the evaluation of intensity volumes: filled voxels count only near a pixel hit
        hit = count > 0
        cov = hit | ((values > 0) & ndimage.binary_dilation(hit, np.ones((3, 3, 3), bool), REACH_VOX))
        covered = cov if covered is None else covered & cov
    if covered is None:
        covered = np.zeros(grid.shape, bool)
    return LabelVolume(masks, covered, grid)
