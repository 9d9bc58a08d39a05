"""SE(3) / SO(3) helpers against independent constructions."""

import numpy as np
import pytest

from mlrecon.geometry import transforms as tf


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(42)


def test_so3_exp_log_round_trip(rng: np.random.Generator) -> None:
    w = rng.normal(size=(200, 3))
    w *= (rng.uniform(0, np.pi - 1e-6, 200) / np.linalg.norm(w, axis=1))[:, None]
    R = tf.so3_exp(w)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(tf.so3_log(R), w, atol=1e-9)


def test_so3_exp_matches_axis_angle_about_z() -> None:
    th = 0.7
    R = tf.so3_exp(np.array([0, 0, th]))
    expected = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    assert np.allclose(R, expected)


def test_log_near_pi_is_stable() -> None:
    for axis in np.eye(3):
        R = tf.so3_exp(axis * (np.pi - 1e-10))
        assert np.allclose(tf.so3_exp(tf.so3_log(R)), R, atol=1e-8)
        assert tf.rotation_angle(R) == pytest.approx(np.pi, abs=1e-6)


def test_quaternion_round_trip_and_sign(rng: np.random.Generator) -> None:
    q = rng.normal(size=(100, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    assert np.allclose(tf.matrix_to_quat_xyzw(tf.quat_xyzw_to_matrix(q)), q, atol=1e-12)


def test_se3_exp_log_and_invert(rng: np.random.Generator) -> None:
    xi = rng.normal(size=(50, 6)) * 0.5
    T = tf.se3_exp(xi)
    assert np.allclose(tf.se3_log(T), xi, atol=1e-9)
    assert np.allclose(T @ tf.invert(T), np.eye(4), atol=1e-12)


def test_interpolate_pose_endpoints_and_midpoint() -> None:
    T0 = tf.make_T(np.eye(3), [0, 0, 0])
    T1 = tf.make_T(tf.so3_exp(np.array([0, 0, 1.0])), [2, 0, 0])
    assert np.allclose(tf.interpolate_pose(T0, T1, 0.0), T0)
    assert np.allclose(tf.interpolate_pose(T0, T1, 1.0), T1)
    mid = tf.interpolate_pose(T0, T1, 0.5)
    assert np.allclose(mid[:3, 3], [1, 0, 0])
    assert tf.rotation_angle(mid[:3, :3]) == pytest.approx(0.5)


def test_rot6d_round_trip(rng: np.random.Generator) -> None:
    R = tf.so3_exp(rng.normal(size=(20, 3)))
    assert np.allclose(tf.matrix_from_rot6d(tf.rot6d_from_matrix(R)), R, atol=1e-12)


def test_look_at_points_z_axis_at_target() -> None:
    T = tf.look_at([0, 0, 1], [0, 0, 0], [0, 1, 0])
    assert np.allclose(T[:3, 2], [0, 0, -1])
    assert np.allclose(tf.transform_points(tf.invert(T), np.array([[0, 0, 0.0]])), [[0, 0, 1]])


def test_pose_difference_gives_metres_and_degrees() -> None:
    from mlrecon.geometry.transforms import make_T, pose_difference, so3_exp

    A = make_T(so3_exp(np.array([0.3, -0.2, 0.1])), np.array([0.1, 0.2, 0.3]))
    B = A @ make_T(so3_exp(np.array([0.0, np.radians(30.0), 0.0])), np.zeros(3))
    B[:3, 3] += np.array([0.03, 0.0, -0.04])
    dt, da = pose_difference(A, B)
    assert dt == pytest.approx(0.05) and da == pytest.approx(30.0)
    assert pose_difference(B, A) == pytest.approx((dt, da))
