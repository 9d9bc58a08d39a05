"""Pose encoding, normalisation, gap handling and the tracker error model of the Pose Refiner."""

from __future__ import annotations

import numpy as np
import pytest

from mlrecon.geometry.transforms import make_T, rotation_angle, so3_exp
from mlrecon.refine.dataset import WindowSampler, make_scan
from mlrecon.refine.encoding import S_P, decode_poses, denormalise, encode_poses, normalise, reference
from mlrecon.refine.gaps import fill_missing, split_segments
from mlrecon.refine.noise import corrupt
from mlrecon.refine.trajectories import MODES, make_clean_trajectory


def _random_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    return make_T(so3_exp(rng.normal(0, 1.0, (n, 3))), rng.normal(0, 0.3, (n, 3)) + [0, 0, 0.5])


def test_encode_decode_round_trip() -> None:
    T = _random_poses(50, np.random.default_rng(0))
    X = encode_poses(T)
    assert X.shape == (9, 50)
    np.testing.assert_allclose(decode_poses(X), T, atol=1e-12)


def test_normalisation_round_trips_and_is_the_papers_affine_map() -> None:
    rng = np.random.default_rng(1)
    X = encode_poses(_random_poses(40, rng))
    ref = reference(X)
    np.testing.assert_array_equal(ref[:6], 0.0)
    np.testing.assert_array_equal(ref[6:], X[6:, 0])
    Xn = normalise(X, ref)
    # Lambda^-1 (X - x_ref): rotation rows untouched, positions relative to frame 0 in units of s_p.
    np.testing.assert_array_equal(Xn[:6], X[:6])
    np.testing.assert_allclose(Xn[6:], (X[6:] - X[6:, :1]) / S_P, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(Xn[6:, 0], 0.0)
    np.testing.assert_allclose(denormalise(Xn, ref), X, rtol=0, atol=1e-15)
    # Batched form.
    Xb = np.stack([X, 2 * X])
    refs = np.stack([ref, 2 * ref])
    np.testing.assert_allclose(denormalise(normalise(Xb, refs), refs), Xb, rtol=0, atol=1e-15)


def test_normalised_positions_are_order_one_on_scans() -> None:
    rng = np.random.default_rng(2)
    for mode in MODES:
        t, T = make_clean_trajectory(mode, 30.0, 30.0, rng)
        Xn = normalise(encode_poses(T), reference(encode_poses(T)))
        assert 0.05 < np.abs(Xn[6:]).max() < 5.0, mode


@pytest.mark.parametrize("mode", MODES)
def test_trajectories_are_smooth_and_realistic(mode: str) -> None:
    t, T = make_clean_trajectory(mode, 40.0, 30.0, np.random.default_rng(3))
    assert T.shape == (1200, 4, 4) and t.shape == (1200,)
    v = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * 30
    assert v.max() < 0.15  # m/s: freehand scanning speed
    w = rotation_angle(np.swapaxes(T[:-1, :3, :3], 1, 2) @ T[1:, :3, :3]) * 30
    assert w.max() < 1.0  # rad/s
    np.testing.assert_allclose(
        T[:, :3, :3].transpose(0, 2, 1) @ T[:, :3, :3], np.tile(np.eye(3), (1200, 1, 1)), atol=1e-9
    )


def test_fill_missing_interpolates_and_holds_ends() -> None:
    t = np.arange(6, dtype=float)
    T = make_T(np.tile(np.eye(3), (6, 1, 1)), np.outer(np.arange(6.0), [1.0, 0, 0]))
    valid = np.array([False, True, False, False, True, False])
    T_bad = T.copy()
    T_bad[~valid] = np.eye(4) * 7
    F = fill_missing(t, T_bad, valid)
    np.testing.assert_allclose(F[1:5, :3, 3], T[1:5, :3, 3])
    np.testing.assert_allclose(F[0], T[1])
    np.testing.assert_allclose(F[5], T[4])
    with pytest.raises(ValueError):
        fill_missing(t, T, np.zeros(6, bool))


def test_split_segments_at_long_gaps() -> None:
    valid = np.ones(30, bool)
    valid[5:8] = False  # 3 missing: kept inside a segment
    valid[12:20] = False  # 8 missing: splits
    valid[:2] = False
    assert split_segments(valid, max_gap=4) == [(2, 12), (20, 30)]
    assert split_segments(valid, max_gap=8) == [(2, 30)]
    assert split_segments(np.zeros(4, bool), 3) == []


def test_error_model_statistics_are_tracker_like() -> None:
    rng = np.random.default_rng(4)
    ape, md, are, missing = [], [], [], []
    for _ in range(6):
        t, T = make_clean_trajectory("free", 60.0, 30.0, rng)
        N, valid = corrupt(t, T, rng)
        e = np.linalg.norm(N[:, :3, 3] - T[:, :3, 3], axis=1)[valid]
        r = rotation_angle(np.swapaxes(N[:, :3, :3], 1, 2) @ T[:, :3, :3])[valid]
        ape.append(e.mean())
        md.append(e.max())
        are.append(np.rad2deg(r.mean()))
        missing.append(1 - valid.mean())
    assert 0.7e-3 < np.mean(ape) < 3e-3  # the paper's raw APE is 1.46 mm
    assert 0.3 < np.mean(are) < 1.5  # 0.75 deg
    assert np.mean(md) > 4 * np.mean(ape)  # spikes make the maximum drift large
    assert 0 < np.mean(missing) < 0.1


def test_window_sampler_shapes_and_reference() -> None:
    rng = np.random.default_rng(5)
    scans = [make_scan(rng, seconds=10.0) for _ in range(3)]
    ws = WindowSampler(scans, 64)
    x, y = ws.batch(rng, np.array([0, 1, 2, 0]))
    assert x.shape == y.shape == (4, 9, 64) and x.dtype == np.float32
    np.testing.assert_array_equal(x[:, 6:, 0], 0.0)  # normalised with the input's first position
    assert np.abs(y[:, 6:, 0]).max() < 0.5  # the clean target is close to it


@pytest.mark.parametrize("mode", MODES)
def test_simulator_trajectories_in_the_camera_frame(mode: str) -> None:
    from mlrecon.refine.trajectories import make_sim_trajectory

    t, T = make_sim_trajectory(mode, 20.0, 30.0, np.random.default_rng(8))
    assert T.shape == (len(t), 4, 4) and len(t) == 600
    z = T[:, :3, 3][:, 2]
    assert 0.3 < z.min() and z.max() < 1.0  # in front of the camera, at the scene's distance
    assert np.all(T[:, 2, 2] > 0.2)  # probe z (into the tissue) points away from the camera


def test_make_scan_sources() -> None:
    rng = np.random.default_rng(9)
    assert make_scan(rng, seconds=5.0, source="sim").source == "sim"
    assert make_scan(rng, seconds=5.0, source="own").source == "own"
    with pytest.raises(ValueError, match="source"):
        make_scan(rng, seconds=5.0, source="other")
