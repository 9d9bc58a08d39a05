"""track.icg's rotation-speed gate: a frame whose pose turns implausibly fast is rejected."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mlrecon.geometry.transforms import make_T, so3_exp
from mlrecon.runtime.messages import CameraInfo
from mlrecon.runtime.stage import StageContext
from mlrecon.stages.track import ICGTrackStage
from mlrecon.track.icg import TrackResult


def _stage(tmp_path: Path, **params: object) -> ICGTrackStage:
    p = {k: v.default for k, v in ICGTrackStage.params.items()} | {"n_views": 20, "n_points": 20, **params}
    st = ICGTrackStage(p, StageContext("track", np.random.default_rng(0), cache_dir=tmp_path))
    st.setup()
    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    st.process("calibration", 0, CameraInfo(K, 160, 120))
    return st


def _scripted(st: ICGTrackStage, T0: np.ndarray, steps: list[np.ndarray]) -> list[bool]:
    """Run the stage's track_frame on frames 1/30 s apart where the tracker 'finds' T0 @ step."""
    st.reset_to(T0, None, None)
    tr = st._ensure()
    valid = []
    for i, step in enumerate(steps):
        target = tr.T @ step  # type: ignore[operator]

        def fake(
            color: np.ndarray, depth: np.ndarray, dt: float = 1 / 30, target: np.ndarray = target
        ) -> TrackResult:
            tr.T = target
            return TrackResult(target, True, 1.0, 0.0, 100, 0)

        tr.track = fake  # type: ignore[method-assign]
        z = np.zeros((120, 160, 3), np.uint8)
        valid.append(st.track_frame(int((i + 1) * 1e9 / 30), z, z[..., 0].astype(np.float32)).valid)
    return valid


def test_a_jump_about_the_axis_is_rejected(tmp_path: Path) -> None:
    T0 = make_T(np.eye(3), np.array([0.0, 0.0, 0.5]))
    small = make_T(so3_exp(np.array([0.0, 0.0, np.radians(2.0)])), np.zeros(3))
    jump = make_T(so3_exp(np.array([0.0, 0.0, np.radians(40.0)])), np.zeros(3))
    st = _stage(tmp_path, speed_gate_after_frames=0)
    assert _scripted(st, T0, [small, small, jump, small]) == [True, True, False, True]
    assert st.rejected_steps == 1
    # after the rejection the tracker went on from the last accepted pose: 3 small steps in all
    assert st.tracker is not None and st.tracker.T is not None
    ang = np.degrees(np.arccos(np.clip((np.trace(st.tracker.T[:3, :3]) - 1) / 2, -1, 1)))
    assert np.isclose(ang, 6.0, atol=1e-6)
    # the limit is a speed: the same 40 degrees after 1/30 s pass at 1500 deg/s, and 0 switches it off
    fast = _stage(tmp_path, max_rotation_speed_dps=1500.0, speed_gate_after_frames=0)
    assert _scripted(fast, T0, [small, jump]) == [True, True]
    off = _stage(tmp_path, max_rotation_speed_dps=0.0, speed_gate_after_frames=0)
    assert _scripted(off, T0, [small, jump]) == [True, True]


def test_the_gate_waits_for_the_frames_after_a_reinitialisation(tmp_path: Path) -> None:
    # a re-initialised pose is a few degrees off and the first frames turn it back fast: not a jump
    T0 = make_T(np.eye(3), np.array([0.0, 0.0, 0.5]))
    small = make_T(so3_exp(np.array([0.0, 0.0, np.radians(2.0)])), np.zeros(3))
    jump = make_T(so3_exp(np.array([0.0, 0.0, np.radians(14.0)])), np.zeros(3))
    st = _stage(tmp_path)  # speed_gate_after_frames 5
    assert _scripted(st, T0, [jump, jump, small, small, jump, jump, small]) == [True] * 5 + [False, True]
    # a new re-initialisation starts the count again
    assert _scripted(st, T0, [small, jump]) == [True, True]


def test_the_stage_passes_the_attached_surface_seed_to_the_tracker(tmp_path: Path) -> None:
    """``attached_seed_votes`` reaches the tracker: 0 seeds nothing at a reset with depth."""
    for votes in (0.0, 8.0):
        st = _stage(tmp_path, attached_seed_votes=votes)
        tr = st._ensure()
        assert tr.cfg.attached_seed_votes == votes
        assert tr.attached is not None
        # a plane 3 cm behind the face, which the handle (towards the camera) passes through
        depth = np.full((120, 160), 0.32, np.float32)
        tr.reset(make_T(np.eye(3), np.array([0.0, 0.0, 0.35])), None, depth)
        assert (tr.attached.weight.sum() > 0) == (votes > 0)
