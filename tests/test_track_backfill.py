"""track.icg's backfill: a re-initialised pose fills the gap before it by tracking backwards."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlrecon.geometry.transforms import pose_difference
from mlrecon.runtime.messages import CameraInfo, DivergenceCheck, Image, Pose
from mlrecon.runtime.stage import StageContext
from mlrecon.stages.track import ICGTrackStage
from mlrecon.track.testscene import TestScene


def _stage(tmp_path: Path, **params: object) -> ICGTrackStage:
    p = {k: v.default for k, v in ICGTrackStage.params.items()} | {"n_views": 100, "n_points": 100, **params}
    st = ICGTrackStage(p, StageContext("track", np.random.default_rng(0), cache_dir=tmp_path))
    st.setup()
    return st


def _check(diverged: bool) -> DivergenceCheck:
    nan = float("nan")
    reason = "tracker has no pose" if diverged else "consistent"
    return DivergenceCheck(diverged, np.full(3, nan), np.full(3, nan), nan, 0.1, reason)


@pytest.mark.parametrize("backfill_s", [0.0, 2.0])
def test_a_reinitialised_pose_fills_the_gap_before_it(tmp_path: Path, backfill_s: float) -> None:
    """A probe sliding along the phantom, with no pose for its first 11 frames (no re-initialisation yet,
    the detector's checks saying so), then a re-initialised pose at the 12th: with ``backfill_s`` the
    11 missing poses come out on ``tracked`` tracked backwards from it, within 2 mm and 2 degrees of the
    truth, in time order; without it they stay missing."""
    rng = np.random.default_rng(0)
    sc = TestScene()
    frames = [sc.render(sc.probe_pose_W(-0.03 + 0.002 * k, 0.01), rng) for k in range(14)]
    st = _stage(tmp_path, backfill_s=backfill_s)
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    dt = 10**9 // 30
    out = []
    for k, f in enumerate(frames):
        t = (k + 1) * dt
        out += st.process("color", t, Image(f.color, "rgb8"))
        out += st.process("depth", t, Image(f.depth, "32FC1"))
        if k in (3, 7, 11):
            out += st.process("divergence", t, _check(True))
            if k == 11:
                out += st.process("reinit", t, Pose(frames[11].T_C_P))
    out += list(st.finish())
    tracked = [(o.log_time_ns, o.payload) for o in out if o.port == "tracked"]
    times = [t for t, _ in tracked]
    assert times == sorted(times) and len(set(times)) == len(times) == 14
    before = [p for t, p in tracked if t < 12 * dt]
    marks = {o.log_time_ns: o.payload.value for o in out if o.port == "backfilled"}
    if backfill_s == 0:
        assert not any(p.valid for p in before) and not marks
        return
    assert all(p.valid for p in before) and st.backfilled == len(before) == 11
    # each filled pose is marked on 'backfilled' at its own time, with how long before the
    # re-initialisation (the 12th frame) it lies; the forward poses are not
    assert sorted(marks) == times[:11]
    assert [marks[t] for t in times[:11]] == pytest.approx([(12 * dt - t) * 1e-9 for t in times[:11]])
    for (t, p), f in zip(tracked[:11], frames, strict=False):
        dtr, drot = pose_difference(np.asarray(p.T), f.T_C_P)
        assert dtr < 0.002 and drot < 2.0, (t // dt, dtr, drot)
    # a pose the evidence does not pin ends the backward pass: with a tiny limit on the rotation std
    # nothing is filled
    strict = _stage(tmp_path, backfill_s=backfill_s, backfill_max_sigma_deg=1e-3)
    strict.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    T_next = frames[11].T_C_P
    assert (
        strict.backfill(T_next, frames[11].color, frames[11].depth, [(0, frames[10].color, frames[10].depth)])
        == {}
    )
    assert (
        len(
            st.backfill(T_next, frames[11].color, frames[11].depth, [(0, frames[10].color, frames[10].depth)])
        )
        == 1
    )


def test_live_runs_do_not_backfill_unless_asked(tmp_path: Path) -> None:
    """Live and realtime runs keep the tracker on the camera: no backward pass unless ``backfill_live``."""

    def stage(**params: object) -> ICGTrackStage:
        p = {k: v.default for k, v in ICGTrackStage.params.items()} | {
            "n_views": 20,
            "n_points": 20,
            **params,
        }
        st = ICGTrackStage(p, StageContext("track", np.random.default_rng(0), cache_dir=tmp_path, live=True))
        st.setup()
        return st

    assert _stage(tmp_path).backfill_ns > 0
    assert stage().backfill_ns == 0
    assert stage(backfill_live=True).backfill_ns == int(ICGTrackStage.params["backfill_s"].default * 1e9)
