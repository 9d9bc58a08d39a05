"""Pose encoding and normalisation of the Pose Refiner (paper section 2), in numpy.

A pose T (4, 4) becomes x = [r; p] in R^9 with r the continuous 6D rotation representation (the first two
columns of R, Zhou et al. 2019) and p the translation in metres. A sequence is normalised as

    X~ = Lambda^-1 (X - x_ref),   Lambda = diag(I_6, s_p I_3),   x_ref = [0_6; p_ref],

with p_ref the first frame's position. The paper uses s_p = 100 with positions in millimetres, so that a
displacement of 10 cm maps to 1. The project keeps positions in metres and uses the same physical scale,
``S_P = 0.1`` m: normalised positions are displacements in units of 10 cm, O(1) over a scan, and the 6D
rotation entries are already in [-1, 1].
"""

from __future__ import annotations

import numpy as np

from mlrecon.geometry.transforms import make_T, matrix_from_rot6d, rot6d_from_matrix

S_P: float = 0.1
"""Spatial scale s_p in metres (the paper's 100 mm)."""


def encode_poses(T: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4), metres -> pose vectors X (9, N): rows 0-5 the 6D rotation, rows 6-8 p in metres."""
    T = np.asarray(T, float)
    return np.concatenate([rot6d_from_matrix(T[:, :3, :3]), T[:, :3, 3]], axis=-1).T.copy()


def decode_poses(X: np.ndarray) -> np.ndarray:
    """Pose vectors X (9, N) -> poses (N, 4, 4); the rotation is re-orthonormalised by Gram-Schmidt."""
    X = np.asarray(X, float)
    return make_T(matrix_from_rot6d(X[:6].T), X[6:9].T)


def reference(X: np.ndarray) -> np.ndarray:
    """x_ref (9,) of a sequence X (9, N): zeros for the rotation rows, the first frame's position."""
    x_ref = np.zeros(9)
    x_ref[6:9] = X[6:9, 0]
    return x_ref


def lam(s_p: float = S_P) -> np.ndarray:
    """The diagonal of Lambda (9,): ones for the rotation rows, s_p for the position rows."""
    d = np.ones(9)
    d[6:9] = s_p
    return d


def normalise(X: np.ndarray, x_ref: np.ndarray, s_p: float = S_P) -> np.ndarray:
    """X~ = Lambda^-1 (X - x_ref); X (9, N) or (B, 9, N), x_ref (9,) or (B, 9)."""
    X = np.asarray(X, float)
    return (X - np.asarray(x_ref, float)[..., :, None]) / lam(s_p)[:, None]


def denormalise(Xn: np.ndarray, x_ref: np.ndarray, s_p: float = S_P) -> np.ndarray:
    """X = Lambda X~ + x_ref, the exact inverse of :func:`normalise`."""
    Xn = np.asarray(Xn, float)
    return Xn * lam(s_p)[:, None] + np.asarray(x_ref, float)[..., :, None]
