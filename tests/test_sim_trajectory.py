"""Trajectories: distances, clinical speeds, tremor band, surface contact, faults, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from mlrecon.errors import UserError
from mlrecon.sim.surface import DomeSurface, FlatSurface
from mlrecon.sim.trajectory import (
    MAX_TWIST_DPS,
    MODES,
    Trajectory,
    make_fault_schedule,
    make_trajectory,
    path_length,
)

NOMINAL = {"linear": (12.5, 0.25), "back-and-forth": (22.4, 0.56), "spiral": (24.0, 0.48)}


@pytest.mark.parametrize("mode", list(NOMINAL))
def test_nominal_distance_without_tremor(mode: str) -> None:
    seconds, dist = NOMINAL[mode]
    for seed in (0, 1, 2):
        traj = Trajectory(mode, seconds, np.random.default_rng(seed), FlatSurface(), tremor_m=0.0)
        _, T = traj.sample(30.0)
        assert 0.75 * dist < path_length(T) < 1.35 * dist


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("surface", [FlatSurface(), DomeSurface()], ids=["flat", "dome"])
def test_contact_rotation_and_speed(mode: str, surface: FlatSurface | DomeSurface) -> None:
    t, T = make_trajectory(mode, 10.0, 30.0, np.random.default_rng(4), surface)
    R = T[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    p = T[:, :3, 3]
    gap = p[:, 2] - surface.height_at(p[:, 0], p[:, 1])
    assert np.all(gap < 0.0005) and np.all(gap > -0.004)  # face pressed in 0-4 mm, never lifted
    n = surface.normal_at(p[:, 0], p[:, 1])
    tilt = np.degrees(np.arccos(np.clip(np.sum(-n * R[:, :, 2], axis=1), -1, 1)))
    assert tilt.max() < 20.0  # probe z within 20 deg of the inward normal
    # Clinical speeds: smoothed speed (tremor averaged out) below 60 mm/s.
    k = 10
    ps = np.stack([np.convolve(p[:, j], np.ones(k) / k, "valid") for j in range(3)], 1)
    v = np.linalg.norm(np.diff(ps, axis=0), axis=1) * 30.0
    assert np.percentile(v, 95) < 0.06 and np.median(v) > 0.005
    # A hand turns the probe about its long axis at clinical rates, even at a spiral's tight centre.
    dR = np.swapaxes(R[:-1], 1, 2) @ R[1:]
    twist = np.degrees(np.abs(np.arctan2(dR[:, 1, 0], dR[:, 0, 0]))) * 30.0
    assert np.percentile(twist, 99) < MAX_TWIST_DPS + 20.0


def test_tremor_band() -> None:
    rate = 200.0
    traj = Trajectory("linear", 8.0, np.random.default_rng(3), FlatSurface(), tremor_m=0.0002)
    t = np.arange(int(8 * rate)) / rate
    still = Trajectory("linear", 8.0, np.random.default_rng(3), FlatSurface(), tremor_m=0.0)
    d = traj.poses(t)[:, :3, 3] - still.poses(t)[:, :3, 3]
    assert 0.00005 < np.sqrt(np.mean(d**2)) < 0.0005  # sub-millimetre
    spec = np.abs(np.fft.rfft(d, axis=0)) ** 2
    f = np.fft.rfftfreq(len(t), 1 / rate)
    band = spec[(f >= 8) & (f <= 12)].sum()
    assert band > 0.95 * spec[f > 1].sum()


def test_deterministic_and_seed_dependent() -> None:
    a = make_trajectory("free", 5.0, 30.0, np.random.default_rng(9))[1]
    b = make_trajectory("free", 5.0, 30.0, np.random.default_rng(9))[1]
    c = make_trajectory("free", 5.0, 30.0, np.random.default_rng(10))[1]
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_fault_schedule_and_motion() -> None:
    rng = np.random.default_rng(5)
    ev = make_fault_schedule(["occlusion", "out-of-view", "rapid"], 14.0, rng)
    assert sorted(e.kind for e in ev) == ["occlusion", "out-of-view", "rapid"]
    for a, b in zip(ev[:-1], ev[1:], strict=True):
        assert b.t0 >= a.t1 + 1.0 - 1e-9
    assert ev[0].t0 >= 1.5 and ev[-1].t1 <= 13.5 + 1e-9
    occ = next(e for e in ev if e.kind == "occlusion")
    assert 0.5 <= occ.t1 - occ.t0 <= 2.0
    rate = 100.0
    traj = Trajectory("back-and-forth", 14.0, np.random.default_rng(6), FlatSurface(), ev)
    t, T = traj.sample(rate)
    v = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * rate
    rapid = next(e for e in ev if e.kind == "rapid")
    assert v[rapid.active(t[1:])].max() > 0.5
    out = next(e for e in ev if e.kind == "out-of-view")
    mid = t[out.active(t)][len(t[out.active(t)]) // 2]
    p_mid = traj.poses(np.array([mid]))[0, :3, 3]
    assert p_mid[2] > 0.2 and abs(p_mid[1]) > 0.3  # lifted and moved well away


def test_bad_inputs() -> None:
    with pytest.raises(UserError, match="mode"):
        make_trajectory("zigzag", 2.0, 30.0, np.random.default_rng(0))
    with pytest.raises(UserError, match="fault"):
        make_fault_schedule(["smoke"], 10.0, np.random.default_rng(0))
    with pytest.raises(UserError, match="too short"):
        make_fault_schedule(["occlusion", "out-of-view", "rapid"], 3.0, np.random.default_rng(0))
