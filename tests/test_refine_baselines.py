"""Baseline pose filters: constant poses stay put, rotations on SO(3), missing frames, noise reduction."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from mlrecon.geometry.transforms import make_T, rotation_angle, so3_exp
from mlrecon.refine.baselines import (
    chordal_mean,
    chordal_median,
    kalman_filter,
    mean_filter,
    median_filter,
    one_euro_filter,
    project_to_so3,
)

N = 120
t = np.arange(N) / 30.0


def _const() -> np.ndarray:
    return np.tile(make_T(so3_exp(np.array([0.4, -1.2, 2.0])), np.array([0.05, -0.02, 0.45])), (N, 1, 1))


FILTERS = {
    "kalman": lambda T, v: kalman_filter(t, T, v),
    "mean": lambda T, v: mean_filter(T, v, 15),
    "median": lambda T, v: median_filter(T, v, 15),
    "one_euro": lambda T, v: one_euro_filter(t, T, v),
}


@pytest.mark.parametrize("name", FILTERS)
def test_constant_pose_is_left_unchanged(name: str) -> None:
    T = _const()
    valid = np.ones(N, bool)
    valid[40:50] = False
    out = FILTERS[name](T, valid)
    np.testing.assert_allclose(out, T, atol=1e-12)


@pytest.mark.parametrize("name", FILTERS)
def test_filters_reduce_jitter_and_keep_missing_values(name: str) -> None:
    rng = np.random.default_rng(0)
    # Slow rotation about a tilted axis plus a slow slide, with 1 mm / 0.5 deg white jitter.
    w = np.array([0.3, 0.5, 2.8])[None] + np.outer(t, [0.0, 0.2, 0.1])
    clean = make_T(so3_exp(w), np.outer(t, [0.01, 0.0, 0.0]) + [0, 0, 0.5])
    noisy = make_T(clean[:, :3, :3] @ so3_exp(rng.normal(0, np.deg2rad(0.5), (N, 3))), clean[:, :3, 3])
    noisy[:, :3, 3] += rng.normal(0, 1e-3, (N, 3))
    valid = np.ones(N, bool)
    valid[60:63] = False
    noisy[~valid] = np.eye(4) * 3  # garbage where missing: must not leak into neighbours
    out = FILTERS[name](noisy, valid)
    np.testing.assert_array_equal(out[~valid], noisy[~valid])
    sl = slice(20, 100)
    v = valid[sl]

    def err(T: np.ndarray) -> tuple[float, float]:
        e = np.linalg.norm(T[sl, :3, 3] - clean[sl, :3, 3], axis=1)[v].mean()
        r = rotation_angle(np.swapaxes(T[sl, :3, :3], 1, 2) @ clean[sl, :3, :3])[v].mean()
        return float(e), float(r)

    (e0, r0), (e1, r1) = err(noisy), err(out)
    assert e1 < 0.9 * e0 and r1 < 0.9 * r0
    R = out[valid, :3, :3]
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.tile(np.eye(3), (len(R), 1, 1)), atol=1e-9)


def test_rotation_averages_are_on_so3_and_not_per_euler_angle() -> None:
    # Rotations about z near +-pi: Euler-angle averaging would give ~0, the chordal mean stays near pi.
    R = so3_exp(np.array([[0, 0, np.pi - 0.05], [0, 0, -np.pi + 0.05], [0, 0, np.pi - 0.02]]))
    w = np.ones(3)
    for M in (chordal_mean(R, w), chordal_median(R, w)):
        assert np.rad2deg(rotation_angle(M)) > 175
        np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-12)
        assert np.linalg.det(M) == pytest.approx(1.0)


def test_chordal_median_rejects_an_outlier() -> None:
    rng = np.random.default_rng(1)
    R0 = so3_exp(np.array([0.2, 0.1, -0.3]))
    R = R0 @ so3_exp(rng.normal(0, 0.01, (9, 3)))
    R[4] = R0 @ so3_exp(np.array([0.0, 0.6, 0.0]))  # a 34 degree spike
    w = np.ones(9)
    med = rotation_angle(chordal_median(R, w).T @ R0)
    mean = rotation_angle(chordal_mean(R, w).T @ R0)
    assert med < 0.01 < mean


def test_project_to_so3_fixes_reflections() -> None:
    M = np.diag([1.0, 1.0, -1.0])
    P = project_to_so3(M)
    assert np.linalg.det(P) == pytest.approx(1.0)


def test_kalman_follows_constant_velocity_without_lag() -> None:
    p = np.outer(t, [0.02, -0.01, 0.0]) + [0, 0, 0.5]
    R = so3_exp(np.outer(t, [0.0, 0.0, 0.5]))
    T = make_T(R, p)
    out = kalman_filter(t, T, np.ones(N, bool))
    np.testing.assert_allclose(out[-20:, :3, 3], p[-20:], atol=1e-5)
    assert rotation_angle(out[-1, :3, :3].T @ R[-1]) < 1e-4


def test_window_must_be_odd() -> None:
    with pytest.raises(ValueError, match="odd"):
        mean_filter(_const(), np.ones(N, bool), 4)


@pytest.mark.parametrize("name", FILTERS)
def test_a_gap_longer_than_the_window_warns_of_nothing_and_stays_missing(name: str) -> None:
    T = _const()
    valid = np.ones(N, bool)
    valid[30:80] = False  # 50 frames: windows of 15 inside the gap hold no valid pose
    T[~valid] = np.eye(4) * 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = FILTERS[name](T, valid)
    np.testing.assert_array_equal(out[~valid], T[~valid])
    np.testing.assert_allclose(out[valid], T[valid], atol=1e-12)
