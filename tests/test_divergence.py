"""The paper's divergence detector: centroids and threshold by hand, the verdicts, the detect.divergence
stage on synthetic frames, and the tracker's hold / release protocol."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlrecon.geometry.transforms import make_T
from mlrecon.render.mesh import bounding_box_dims, make_linear_probe
from mlrecon.runtime.messages import CameraInfo, DivergenceCheck, Image, Pose
from mlrecon.runtime.stage import Out, StageContext
from mlrecon.stages.detect import DivergenceDetector
from mlrecon.stages.track import HeldPoses
from mlrecon.track.divergence import check, divergence_threshold, tracked_centroid_bbox, visual_centroid
from mlrecon.track.testscene import TestScene

K = np.array([[500.0, 0, 4], [0, 500.0, 3], [0, 0, 1]])


def test_visual_centroid_by_hand() -> None:
    mask = np.zeros((7, 9), np.uint8)
    depth = np.zeros((7, 9), np.float32)
    mask[3, 4] = mask[3, 5] = mask[2, 4] = 255
    depth[3, 4] = 0.5  # principal point -> (0, 0, 0.5)
    depth[3, 5] = 1.0  # u - cx = 1 -> x = 1/500 * 1.0
    depth[2, 4] = 5.0  # outside [d_min, d_max]: ignored
    mask[0, 0] = 0
    depth[0, 0] = 0.7  # outside the mask: ignored
    c, n = visual_centroid(mask, depth, K, 0.1, 2.0, min_pixels=1)
    assert n == 2
    assert c == pytest.approx([(0 + 0.002) / 2, 0.0, 0.75])
    assert visual_centroid(mask, depth, K, 0.1, 2.0, min_pixels=3)[0] is None


def test_threshold_formula() -> None:
    dims = np.array([0.05, 0.02, 0.15])
    assert divergence_threshold(dims) == pytest.approx(np.linalg.norm(dims) / 2 * 0.8 + 0.030)
    assert divergence_threshold(dims, eta=0.0, delta_0=0.01) == pytest.approx(0.01)


def test_bbox_centroid_and_verdicts() -> None:
    v = np.array([[0, 0, 0], [0.02, 0.04, -0.1]])
    T = make_T(np.eye(3), [0.1, 0, 0.5])
    assert tracked_centroid_bbox(T, v) == pytest.approx([0.11, 0.02, 0.45])
    ok = check(np.zeros(3), np.array([0.05, 0, 0]), 0.09)
    assert ok.valid and not ok.diverged and ok.distance_m == pytest.approx(0.05)
    bad = check(np.zeros(3), np.array([0.1, 0, 0]), 0.09)
    assert bad.diverged
    hidden = check(None, np.zeros(3), 0.09)
    assert not hidden.valid and not hidden.diverged
    untracked = check(np.zeros(3), None, 0.09)
    assert untracked.diverged and untracked.valid


def _detector(tmp_path: Path, mode: str = "visible") -> DivergenceDetector:
    params = {k: p.default for k, p in DivergenceDetector.params.items()}
    params["tracked_centroid"] = mode
    st = DivergenceDetector(params, StageContext("detect", np.random.default_rng(0), cache_dir=tmp_path))
    st.setup()
    return st


@pytest.mark.parametrize("mode", ["visible", "bbox"])
def test_detector_stage(tmp_path: Path, mode: str) -> None:
    rng = np.random.default_rng(0)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0), rng)
    st = _detector(tmp_path, mode)
    assert st.threshold == pytest.approx(divergence_threshold(bounding_box_dims(make_linear_probe())))
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    mask = Image(f.mask.astype(np.uint8) * 255, "mono8")

    def run(t: int, pose: Pose, m: Image = mask) -> DivergenceCheck:
        out = list(st.process("depth", t, Image(f.depth, "32FC1")))
        out += list(st.process("pose", t, pose))
        assert not out  # waits for the mask
        out = list(st.process("mask", t, m))
        assert len(out) == 1 and out[0].port == "divergence" and out[0].log_time_ns == t
        return out[0].payload

    good = run(1, Pose(f.T_C_P))
    assert good.valid and not good.diverged
    limit = 0.012 if mode == "visible" else 0.05  # the visible-surface centroid matches c_vis closely
    assert good.distance_m < limit
    far = f.T_C_P.copy()
    far[:3, 3] += [0.12, 0.0, 0.0]
    assert run(2, Pose(far)).diverged
    assert run(3, Pose.missing()).diverged
    hidden = run(4, Pose(f.T_C_P), Image(np.zeros_like(mask.data), "mono8"))
    assert not hidden.valid and not hidden.diverged


def _times(outs: list[Out]) -> list[tuple[int, bool]]:
    return [(o.log_time_ns, o.payload.valid) for o in outs]


def test_held_poses_protocol() -> None:
    h = HeldPoses(max_hold_ns=10**9)
    T = np.eye(4)
    for t in range(1, 5):
        assert h.add(t, Pose(T)) == []
    # consistent check at t=2: releases 1, 2 as they are
    assert _times(h.verdict(2, diverged=False)) == [(1, True), (2, True)]
    # divergence at t=4: 3 released missing, 4 waits for the reinit
    assert _times(h.verdict(4, diverged=True)) == [(3, False)]
    assert h.add(5, Pose(T)) == []
    out = h.reinit(4, Pose(T))
    assert _times(out) == [(4, True)]
    # a failed reinit is released as missing
    h.add(6, Pose(T))
    assert _times(h.verdict(6, diverged=True)) == [(5, False)]
    assert _times(h.reinit(6, Pose.missing())) == [(6, False)]
    assert h.flush() == []


def test_held_poses_release_after_max_hold() -> None:
    h = HeldPoses(max_hold_ns=100)
    assert h.add(0, Pose(np.eye(4))) == []
    assert _times(h.add(150, Pose(np.eye(4)))) == [(0, True)]
    assert _times(h.flush()) == [(150, True)]


def test_bench_classifies_alarms_by_the_truth() -> None:
    # the bench's false-alarm definition: a diverged check while the tested pose was in fact right
    import importlib.util

    from mlrecon.eval.poses import PoseSeries

    path = Path(__file__).resolve().parents[1] / "bench" / "track.py"
    spec = importlib.util.spec_from_file_location("bench_track_alarms", path)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    T = make_T(np.eye(3), [0.0, 0.0, 0.5])
    off = make_T(np.eye(3), [0.02, 0.0, 0.5])  # 20 mm off: wrong
    t = [0, 1, 2, 3, 4, 5, 6, 7]
    truth = PoseSeries.from_samples((k, T, True) for k in t)
    raw = PoseSeries.from_samples(
        [
            (0, T, False),
            (1, T, True),
            (2, T, True),
            (3, off, True),
            (4, off, True),
            (5, T, False),
            (6, T, True),
            (7, T, True),
        ]
    )

    def c(diverged: bool, valid: bool = True) -> DivergenceCheck:
        return DivergenceCheck(np.zeros(3), np.zeros(3), 0.0, 0.1, diverged, valid)

    checks = [
        (0, c(True)),
        (1, c(False)),
        (2, c(True)),
        (3, c(True)),
        (4, c(False)),
        (5, c(True)),
        (6, c(False, False)),
        (7, c(True)),
    ]
    out = mod.classify_checks(checks, raw, truth)
    # t=0: before the first pose; 2, 7: right pose, diverged; 3: wrong, diverged; 4: wrong, consistent;
    # 5: no pose; 6: not visible; 1: right and consistent
    assert out == {
        "false_alarms": 2,
        "true_alarms": 1,
        "no_pose_checks": 1,
        "missed": 1,
        "correct_rejections": 1,
        "not_visible": 1,
    }
    # a looser notion of right turns the true alarm into a false one
    assert mod.classify_checks(checks, raw, truth, alarm_m=0.03)["false_alarms"] == 3


@pytest.mark.parametrize("with_color", [True, False])
def test_detector_twin_test(tmp_path: Path, with_color: bool) -> None:
    # the centroid test cannot see a pose turned by 180 degrees about the probe axis; the twin test can,
    # after twin_checks consecutive checks, and leaves the right pose alone
    from mlrecon.geometry.transforms import so3_exp
    from mlrecon.stages.detect import TWIN_REASON

    rng = np.random.default_rng(0)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.3, 2.5])), rng)
    st = _detector(tmp_path)
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    twin = f.T_C_P @ make_T(so3_exp(np.array([0.0, 0.0, np.pi])), np.zeros(3))

    def run(t: int, T: np.ndarray) -> DivergenceCheck:
        if with_color:
            st.process("color", t, Image(f.color, "rgb8"))
        st.process("depth", t, Image(f.depth, "32FC1"))
        st.process("pose", t, Pose(T))
        out = list(st.process("mask", t, Image(f.mask.astype(np.uint8) * 255, "mono8")))
        return out[0].payload

    assert not any(run(t, f.T_C_P).diverged for t in (1, 2, 3))
    first = run(4, twin)
    assert not first.diverged and first.reason == "consistent"  # one check is not enough
    second = run(5, twin)
    assert second.diverged and second.reason == TWIN_REASON
    assert second.distance_m < second.threshold_m  # the centroids agree: only the twin test saw it
    # the count starts again after a right pose
    assert not run(6, twin).diverged and not run(7, f.T_C_P).diverged and not run(8, twin).diverged


def test_held_poses_keep_a_gap_for_the_backfill() -> None:
    """With a backfill window the missing poses of a gap wait for the next re-initialisation, which
    replaces those it could fill; a failed re-initialisation keeps the gap; gap poses older than the
    window go out as missing; the order of release is always the order of time."""
    h = HeldPoses(max_hold_ns=2, backfill_ns=10)
    T = np.eye(4)
    assert h.add(1, Pose(T)) == []
    assert _times(h.verdict(2, diverged=True)) == []  # 1 marked missing, held for the backfill
    for t in (3, 4, 5):
        assert h.add(t, Pose.missing(), gap=True) == []
    assert h.reinit(2, Pose.missing()) == []  # the search failed: the gap stays held
    assert h.gap_before(5) == [4, 3, 2, 1]
    assert h.add(6, Pose.missing(), gap=True) == []
    out = h.reinit(6, Pose(T), filled={4: Pose(T), 5: Pose(T)})
    assert _times(out) == [(1, False), (2, False), (3, False), (4, True), (5, True), (6, True)]
    # a gap longer than the window: its oldest poses go out, missing, as the window passes them
    for t in range(7, 20):
        out = h.add(t, Pose.missing(), gap=True)
    assert _times(out) == [(9, False)] and h.gap_before(20)[-1] == 10
    assert [t for t, _ in _times(h.flush())] == list(range(10, 20))
    # without a window the gap goes out as before
    plain = HeldPoses(max_hold_ns=2)
    plain.add(1, Pose.missing(), gap=True)
    assert _times(plain.add(3, Pose.missing(), gap=True)) == [(1, False)]
