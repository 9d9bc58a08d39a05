"""Global pose search and the reinit.global stage."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from mlrecon.geometry.transforms import rotation_angle
from mlrecon.render.mesh import make_linear_probe
from mlrecon.runtime.messages import CameraInfo, DivergenceCheck, Image, Pose
from mlrecon.runtime.stage import StageContext
from mlrecon.stages.reinit import GlobalReinit
from mlrecon.track.global_search import global_search, hypotheses
from mlrecon.track.testscene import Frame, TestScene
from mlrecon.track.view_model import cached_view_model


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


def test_hypotheses_look_along_the_ray(cache: Path) -> None:
    vm = cached_view_model(make_linear_probe(), cache, n_views=500)
    ray = np.array([0.1, -0.2, 1.0])
    R, views = hypotheses(vm, ray, 4)
    assert R.shape == (2000, 3, 3) and np.allclose(np.linalg.det(R), 1)
    # each hypothesis shows its view direction to the camera: R d_view points back along the ray
    d = np.einsum("nij,nj->ni", R, vm.directions[views])
    assert np.allclose(d @ (ray / np.linalg.norm(ray)), -1, atol=1e-9)


def test_search_finds_the_pose(cache: Path) -> None:
    vm = cached_view_model(make_linear_probe(), cache, n_views=500)
    sc = TestScene()
    rng = np.random.default_rng(5)
    ok = 0
    for x, tilt in ((-0.04, [0.2, 0.1, 0.5]), (0.05, [-0.1, 0.25, -1.2]), (0.0, [0.0, 0.3, 2.5])):
        f = sc.render(sc.probe_pose_W(x, 0.0, np.array(tilt)), rng)
        t0 = time.perf_counter()
        res = global_search(vm, sc.probe, f.mask, f.depth, f.color, sc.K)
        assert time.perf_counter() - t0 < 10.0
        assert res.T is not None
        e = np.linalg.norm(res.T[:3, 3] - f.T_C_P[:3, 3])
        a = np.degrees(rotation_angle(res.T[:3, :3].T @ f.T_C_P[:3, :3]))
        ok += int(e < 0.005 and a < 5.0 and res.score > 0.6)
    assert ok >= 2


def _pose(outs: object) -> Pose:
    """The pose of one diverged check's outputs (the pose, and with a valid one its twin flag)."""
    out = list(outs)  # type: ignore[call-overload]
    poses = [o.payload for o in out if o.port == "pose"]
    flags = [o.payload.value for o in out if o.port == "twin"]
    assert len(poses) == 1 and len(flags) == int(poses[0].valid), out
    return poses[0]


def _new_stage(cache: Path) -> tuple[GlobalReinit, Frame]:
    """A reinit.global stage with default params and calibration given, and a frame of the test scene."""
    p = {k: v.default for k, v in GlobalReinit.params.items()}
    st = GlobalReinit(p, StageContext("reinit", np.random.default_rng(0), cache_dir=cache))
    st.setup()
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.1, 0.2, 0.3])), np.random.default_rng(0))
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    return st, f


def test_stage_emits_one_pose_per_divergence(cache: Path) -> None:
    st, f = _new_stage(cache)
    for t in (1, 2):
        st.process("color", t, Image(f.color, "rgb8"))
        st.process("depth", t, Image(f.depth, "32FC1"))
    st.process("mask", 1, Image(f.mask.astype(np.uint8) * 255, "mono8"))
    st.process("mask", 2, Image(np.zeros(f.mask.shape, np.uint8), "mono8"))
    chk = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True)
    assert list(st.process("divergence", 1, DivergenceCheck(np.zeros(3), np.zeros(3), 0.0, 0.1, False))) == []
    out = list(st.process("divergence", 1, chk))
    assert [o.port for o in out] == ["pose", "twin"] and all(o.log_time_ns == 1 for o in out)
    assert out[0].payload.valid and out[1].payload.value == 1.0  # the ridge in view: the twin decided
    assert np.linalg.norm(out[0].payload.T[:3, 3] - f.T_C_P[:3, 3]) < 0.01
    # an empty mask: a missing pose (and no twin flag), no exception
    out2 = list(st.process("divergence", 2, chk))
    assert len(out2) == 1 and not out2[0].payload.valid
    # a check with no frame buffered at its time
    assert not _pose(st.process("divergence", 99, chk)).valid


def test_a_refused_search_says_why_once_until_a_pose_is_emitted(cache: Path) -> None:
    st, f = _new_stage(cache)
    logged: list[str] = []
    st.context.log = logged.append
    chk = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True)
    empty = Image(np.zeros(f.mask.shape, np.uint8), "mono8")
    full = Image(f.mask.astype(np.uint8) * 255, "mono8")
    for t, mask in ((1, empty), (2, empty), (3, full), (4, empty)):
        st.process("color", t, Image(f.color, "rgb8"))
        st.process("depth", t, Image(f.depth, "32FC1"))
        st.process("mask", t, mask)
        assert _pose(st.process("divergence", t, chk)).valid == (t == 3)
    refusals = [m for m in logged if "no pose" in m]
    # the first refusal is said, the second (same reason) is not, and after the emitted pose it is again
    assert len(refusals) == 2, logged
    assert refusals[0].startswith("t=0.00 s: no pose: the mask has too few pixels with valid depth to search")


def test_a_refusal_is_said_again_once_the_track_was_seen_right(cache: Path) -> None:
    """Tracking can come back without a pose of ours (track.foundationpose registers itself again): a
    consistent check on a valid raw pose lets the next refusal of the same reason be logged again."""
    st, f = _new_stage(cache)
    logged: list[str] = []
    st.context.log = logged.append
    diverged = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True)
    consistent = DivergenceCheck(np.zeros(3), np.zeros(3), 0.01, 0.1, False)
    empty = Image(np.zeros(f.mask.shape, np.uint8), "mono8")
    for t in (1, 2, 4):
        st.process("color", t, Image(f.color, "rgb8"))
        st.process("depth", t, Image(f.depth, "32FC1"))
        st.process("mask", t, empty)
    st.process("divergence", 1, diverged)
    st.process("divergence", 2, diverged)
    assert sum("no pose" in m for m in logged) == 1
    st.process("pose", 3, Pose(f.T_C_P))
    st.process("divergence", 3, consistent)
    st.process("divergence", 4, diverged)
    assert sum("no pose" in m for m in logged) == 2, logged


@pytest.mark.parametrize("min_visible", [0.0, 0.6])
def test_a_decided_pose_of_a_mostly_hidden_probe_needs_min_visible(cache: Path, min_visible: float) -> None:
    from mlrecon.render.mesh import make_box

    sc = TestScene()
    vz = sc.probe.vertices[:, 2]
    length = float(vz.max() - vz.min())
    # a hand over the handle half: the head and its ridge show (the twin is decided), 45 % of the probe
    sc.hand = make_box((0.10, 0.06, 0.45 * length), (0.0, 0.0, float(vz.min()) + 0.25 * length))
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.1, 0.2, 0.3])), np.random.default_rng(0))
    p = {k: v.default for k, v in GlobalReinit.params.items()} | {"min_visible": min_visible}
    logged: list[str] = []
    st = GlobalReinit(p, StageContext("reinit", np.random.default_rng(0), cache_dir=cache, log=logged.append))
    st.setup()
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    st.process("color", 1, Image(f.color, "rgb8"))
    st.process("depth", 1, Image(f.depth, "32FC1"))
    st.process("mask", 1, Image(f.mask.astype(np.uint8) * 255, "mono8"))
    pose = _pose(st.process("divergence", 1, DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True)))
    if min_visible == 0.0:
        assert pose.valid and np.linalg.norm(pose.T[:3, 3] - f.T_C_P[:3, 3]) < 0.01
    else:
        assert not pose.valid and st.last_reason == "probe mostly hidden"
        assert any("(min_visible)" in m and "% visible" in m for m in logged), logged


def test_a_half_hidden_decided_pose_needs_the_previous_search_to_agree(cache: Path) -> None:
    from mlrecon.geometry.transforms import make_T
    from mlrecon.render.mesh import make_box

    sc = TestScene()
    vz = sc.probe.vertices[:, 2]
    length = float(vz.max() - vz.min())
    sc.hand = make_box((0.10, 0.06, 0.45 * length), (0.0, 0.0, float(vz.min()) + 0.25 * length))
    T_W = sc.probe_pose_W(0.0, 0.0, np.array([0.1, 0.2, 0.3]))
    rng = np.random.default_rng(0)
    frames = {
        1: sc.render(T_W, rng),
        2: sc.render(T_W, rng),
        3: sc.render(T_W @ make_T(np.eye(3), [0, 0.04, 0]), rng),
    }
    # every pose of this scene counts as half hidden, so only the agreement decides
    p = {k: v.default for k, v in GlobalReinit.params.items()} | {"agree_below_visible": 1.0}
    logged: list[str] = []
    st = GlobalReinit(p, StageContext("reinit", np.random.default_rng(0), cache_dir=cache, log=logged.append))
    st.setup()
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    ms = 1_000_000  # checks a millisecond apart: well within agree_gap_s

    def check(i: int) -> Pose:
        f = frames[i]
        st.process("color", i * ms, Image(f.color, "rgb8"))
        st.process("depth", i * ms, Image(f.depth, "32FC1"))
        st.process("mask", i * ms, Image(f.mask.astype(np.uint8) * 255, "mono8"))
        return _pose(
            st.process("divergence", i * ms, DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True))
        )

    first = check(1)
    assert not first.valid and st.last_reason == "half hidden, not confirmed"
    assert any("agree_below_visible" in m and "% visible" in m for m in logged), logged
    second = check(2)  # the same probe again: the two searches agree
    assert second.valid and np.linalg.norm(second.T[:3, 3] - frames[2].T_C_P[:3, 3]) < 0.01
    moved = check(3)  # 40 mm away from the last search's pose: no agreement, no pose
    assert not moved.valid and st.last_reason == "half hidden, not confirmed"


def test_distinct_starts_are_equal_up_to_a_quarter_turn_about_the_axis() -> None:
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.track.global_search import _same_start

    A = make_T(so3_exp(np.array([0.3, -0.2, 0.1])), np.array([0.0, 0.05, 0.6]))

    def turned(axis: np.ndarray, deg: float, shift: float = 0.0) -> np.ndarray:
        return A @ make_T(so3_exp(np.radians(deg) * axis), np.array([shift, 0.0, 0.0]))

    z, x = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    # a quarter or half turn about the probe axis is refined from every start anyway: the same start
    assert all(_same_start(A, turned(z, a), 0.01, 20.0) for a in (90.0, 180.0, 270.0, 95.0))
    # tilted, or moved, it is another start
    assert not _same_start(A, turned(x, 30.0), 0.01, 20.0)
    assert not _same_start(A, turned(z, 45.0), 0.01, 20.0)
    assert not _same_start(A, turned(z, 0.0, shift=0.02), 0.01, 20.0)
    # with starts at half turns only, a quarter turn is a distinct start; a half turn is not
    assert not _same_start(A, turned(z, 90.0), 0.01, 20.0, axis_turns=2)
    assert _same_start(A, turned(z, 180.0), 0.01, 20.0, axis_turns=2)


def test_twin_decided_by_depth_and_colour_where_the_mask_misses_the_ridge() -> None:
    # a colour segmenter tends to leave the probe's small, differently coloured parts (the default mesh's red
    # orientation ridge) out of its mask: the twin test must then still see the ridge in depth and colour
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.render.rasterizer import render
    from mlrecon.track.twin import twin_costs

    flip = make_T(so3_exp(np.array([0.0, 0.0, np.pi])), np.zeros(3))
    sc = TestScene(width=320, height=240)
    rng = np.random.default_rng(3)
    decided = 0
    for x, tilt in ((-0.04, [0.2, 0.1, 0.5]), (0.0, [0.0, 0.3, 2.5]), (0.02, [0.1, -0.2, 0.0])):
        f = sc.render(sc.probe_pose_W(x, 0.0, np.array(tilt)), rng)
        r = render(sc.probe, f.T_C_P, sc.K, sc.width, sc.height)
        red = r.mask & (r.color[..., 0].astype(int) > r.color[..., 1].astype(int) + 60)
        assert red.sum() > 10  # the ridge is in view
        m = f.mask & ~red
        c_true, c_twin, n = twin_costs(sc.probe, f.T_C_P, f.T_C_P @ flip, m, f.depth, sc.K, f.color)
        assert n > 0 and c_true < c_twin
        # the mask's silhouette alone (the older rule) cannot tell them apart as clearly
        o_true, o_twin, _ = twin_costs(
            sc.probe, f.T_C_P, f.T_C_P @ flip, m, f.depth, sc.K, f.color, use_mask=True
        )
        decided += int(c_twin - c_true > max(o_twin - o_true, 0.0) + 0.02)
    assert decided == 3
    # a one-pixel misalignment of the pose does not flip the decision
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.3, 2.5])), rng)
    T = f.T_C_P.copy()
    T[:3, 3] += T[2, 3] / sc.K[0, 0] * np.array([1.0, 0.0, 0.0])
    c_true, c_twin, _ = twin_costs(sc.probe, T, T @ flip, f.mask, f.depth, sc.K, f.color)
    assert c_true < c_twin


def test_rival_score_leaves_out_near_poses_and_the_twin() -> None:
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.track.global_search import rival_score

    T = make_T(so3_exp(np.array([0.1, 0.2, 0.3])), np.array([0.0, 0.0, 0.5]))
    near = T @ make_T(so3_exp(np.radians([0.0, 0.0, 5.0])), np.array([0.003, 0.0, 0.0]))
    twin = T @ make_T(so3_exp(np.array([0.0, 0.0, np.pi])), np.zeros(3))
    turned = T @ make_T(so3_exp(np.radians([0.0, 0.0, 40.0])), np.zeros(3))
    shifted = T @ make_T(np.eye(3), np.array([0.0, 0.0, 0.03]))
    assert rival_score(T, [(0.9, T), (0.8, near), (0.85, twin)]) == 0.0
    assert rival_score(T, [(0.9, T), (0.8, near), (0.7, turned), (0.6, shifted)]) == 0.7
    assert rival_score(T, [(0.5, shifted)]) == 0.5


def _hand_over_the_head(sc: TestScene) -> None:
    from mlrecon.render.mesh import make_box

    vz = sc.probe.vertices[:, 2]
    length = float(vz.max() - vz.min())
    sc.hand = make_box((0.10, 0.06, 0.55 * length), (0.0, 0.0, float(vz.min()) + 0.62 * length))


def test_search_with_the_hand_over_half_the_probe(cache: Path) -> None:
    # only the handle end shows: the view's visible centroid is far from the cloud's, so the translation
    # needs the shifts along the probe axis, and the hidden points must not count as misses
    vm = cached_view_model(make_linear_probe(), cache, n_views=500)
    sc = TestScene()
    _hand_over_the_head(sc)
    rng = np.random.default_rng(5)
    for x, tilt in ((0.0, [0.0, 0.3, 2.5]), (0.02, [0.1, -0.2, 0.0])):
        f = sc.render(sc.probe_pose_W(x, 0.0, np.array(tilt)), rng)
        res = global_search(vm, sc.probe, f.mask, f.depth, f.color, sc.K)
        assert res.T is not None
        assert np.linalg.norm(res.T[:3, 3] - f.T_C_P[:3, 3]) < 0.005
        a = np.degrees(rotation_angle(res.T[:3, :3].T @ f.T_C_P[:3, :3]))
        assert min(a, 180.0 - a) < 15.0  # the ridge is under the hand: the twin is a fair answer
        old = global_search(
            vm,
            sc.probe,
            f.mask,
            f.depth,
            f.color,
            sc.K,
            axis_shifts=(),
            occluded_cost=1.0,
            occluded_contour=False,
        )
        assert old.T is None or np.linalg.norm(old.T[:3, 3] - f.T_C_P[:3, 3]) > 0.02


def test_a_symmetric_object_gives_an_ambiguous_search(tmp_path: Path) -> None:
    # a plain box looks the same turned by 180 degrees about x or y (the twin about z is not a rival):
    # rivals score as well as the best, so the search cannot be sure
    from mlrecon.render.mesh import make_box
    from mlrecon.track.global_search import SearchResult

    box = make_box((0.04, 0.02, 0.12), (0.0, 0.0, -0.06))
    vm = cached_view_model(box, tmp_path, n_views=100, n_surface=100, n_contour=100)
    sc = TestScene(probe=box, hand=False)
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.1, 0.2, 0.3])), np.random.default_rng(0))
    res = global_search(vm, box, f.mask, f.depth, f.color, sc.K, n_candidates=48)
    assert isinstance(res, SearchResult) and res.T is not None
    assert np.linalg.norm(res.T[:3, 3] - f.T_C_P[:3, 3]) < 0.02
    assert res.score - res.rival_score < GlobalReinit.params["min_margin"].default


def test_stage_rejects_an_ambiguous_search(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import mlrecon.stages.reinit as reinit
    from mlrecon.track.global_search import SearchResult

    # the score and rival rules alone (the scripted pose renders nothing, so no visibility rules)
    p = {k: v.default for k, v in GlobalReinit.params.items()} | {
        "min_visible": 0.0,
        "agree_below_visible": 0.0,
    }
    st = GlobalReinit(p, StageContext("reinit", np.random.default_rng(0), cache_dir=cache))
    st.setup()
    st.process("calibration", 0, CameraInfo(np.diag([500.0, 500.0, 1.0]), 64, 48))
    for port, img in (
        ("color", Image(np.zeros((48, 64, 3), np.uint8), "rgb8")),
        ("depth", Image(np.ones((48, 64), np.float32), "32FC1")),
        ("mask", Image(np.full((48, 64), 255, np.uint8), "mono8")),
    ):
        st.process(port, 1, img)
    chk = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True)
    T = np.eye(4)
    for score, rival, valid in ((0.8, 0.77, False), (0.8, 0.70, True), (0.40, 0.0, False), (0.5, 0.3, True)):
        monkeypatch.setattr(
            reinit,
            "global_search",
            lambda *a, s=score, r=rival, **k: SearchResult(T, s, 0.9, 0.9, 1, r, 0.3, (60, 50)),
        )
        assert _pose(st.process("divergence", 1, chk)).valid == valid, (score, rival)


def test_twin_pixels_and_the_twin_decision() -> None:
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.render.mesh import make_box
    from mlrecon.stages.reinit import twin_decided
    from mlrecon.track.global_search import SearchResult
    from mlrecon.track.twin import twin_pixels

    flip = make_T(so3_exp(np.array([0.0, 0.0, np.pi])), np.zeros(3))
    sc = TestScene(hand=False)
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.3, 2.5])), np.random.default_rng(0))
    n_all, n_vis = twin_pixels(sc.probe, f.T_C_P, f.T_C_P @ flip, f.depth, sc.K)
    assert n_vis >= 20  # the ridge in plain view
    hidden = f.depth.copy()
    hidden[:] = 0.1  # something right in front of the camera hides every pixel
    assert twin_pixels(sc.probe, f.T_C_P, f.T_C_P @ flip, hidden, sc.K) == (n_all, 0)
    box = make_box((0.04, 0.02, 0.12), (0.0, 0.0, -0.06))
    assert twin_pixels(box, f.T_C_P, f.T_C_P @ flip, f.depth, sc.K) == (0, 0)

    def res(margin: float, pixels: tuple[int, int]) -> SearchResult:
        return SearchResult(np.eye(4), 0.8, 0.9, 0.9, 1, 0.0, margin, pixels)

    assert twin_decided(res(0.3, (60, 50)), 0.1, 10)
    assert not twin_decided(res(0.05, (60, 50)), 0.1, 10)  # too close to call
    assert not twin_decided(res(0.3, (60, 5)), 0.1, 10)  # the ridge is under the hand
    # the mesh looks the same as its twin from here: a coin flip, not a decision
    assert not twin_decided(res(float("nan"), (3, 0)), 0.1, 10)
    # votes of the search's neighbouring poses: decided only when all that see enough differing pixels
    # pick the same twin by the margin
    voted = res(0.2, (60, 50))
    voted.twin_votes = [(0.3, 50), (0.2, 40)]
    assert twin_decided(voted, 0.1, 10)
    voted.twin_votes = [(0.3, 50), (-0.05, 40)]  # one neighbour prefers the twin
    assert not twin_decided(voted, 0.1, 10)
    voted.twin_votes = [(0.3, 50), (-0.3, 5)]  # a neighbour that sees 5 differing pixels abstains
    assert twin_decided(voted, 0.1, 10, voter_min_pixels=10)
    assert not twin_decided(voted, 0.1, 10, voter_min_pixels=5)
    voted.twin_votes = [(0.3, 5)]  # no vote counts
    assert not twin_decided(voted, 0.1, 10, voter_min_pixels=10)


def test_twin_votes_of_neighbouring_poses() -> None:
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.track.twin import FLIP, twin_votes

    sc = TestScene(hand=False)
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.3, 2.5])), np.random.default_rng(0))
    T = f.T_C_P
    near = T @ make_T(so3_exp(np.radians([0.0, 1.0, 2.0])), np.array([0.001, 0.0, 0.0]))
    far = T @ make_T(so3_exp(np.radians([0.0, 0.0, 60.0])), np.zeros(3))
    tried = [(0.9, T), (0.5, far), (0.8, near @ FLIP), (0.7, near)]
    votes = twin_votes(sc.probe, T, tried, f.mask, f.depth, sc.K, f.color, k=5)
    assert len(votes) == 3  # the far pose does not vote
    assert all(v > 0.1 and n >= 20 for v, n in votes)  # the ridge in view: all for the true pose
    # the same votes, for the twin: all against it
    twin = twin_votes(sc.probe, T @ FLIP, tried, f.mask, f.depth, sc.K, f.color, k=2)
    assert len(twin) == 2 and all(v < -0.1 for v, _n in twin)


def test_half_turn_symmetry_of_meshes() -> None:
    from mlrecon.render.mesh import Mesh, make_box
    from mlrecon.track.twin import looks_half_turn_symmetric

    sym, geo, col = looks_half_turn_symmetric(make_box((0.04, 0.02, 0.12), (0.0, 0.0, -0.06)))
    assert sym and geo < 0.005 and col == 0.0  # a box on the axis
    assert not looks_half_turn_symmetric(make_box((0.04, 0.02, 0.12), (0.005, 0.0, -0.06)))[0]  # off it
    sym, geo, col = looks_half_turn_symmetric(make_linear_probe())  # the ridge: in shape and colour
    assert not sym and geo > 0.005 and col > 0.02
    box = make_box((0.04, 0.02, 0.12), (0.0, 0.0, -0.06))
    colors = np.full((len(box.faces), 3), 128, np.uint8)
    n = box.face_normals()
    colors[n[:, 0] > 0.9] = (200, 60, 40)  # one side coloured: the camera can tell
    assert not looks_half_turn_symmetric(Mesh(box.vertices, box.faces, colors))[0]


def test_half_turn_symmetry_is_measured_once_per_mesh(monkeypatch: pytest.MonkeyPatch) -> None:
    """reinit.global and detect.divergence both ask at set-up: the second asks the cache."""
    from mlrecon.render.mesh import make_box
    from mlrecon.track import twin

    box = make_box((0.03, 0.02, 0.11), (0.0, 0.0, -0.05))
    first = twin.looks_half_turn_symmetric(box)

    def fail(*_a: object, **_k: object) -> tuple[float, float]:
        raise AssertionError("measured again")

    monkeypatch.setattr(twin, "half_turn_asymmetry", fail)
    assert twin.looks_half_turn_symmetric(make_box((0.03, 0.02, 0.11), (0.0, 0.0, -0.05))) == first


def test_twin_by_prior() -> None:
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.stages.reinit import FLIP, twin_by_prior

    T = make_T(so3_exp(np.array([0.1, 0.2, 0.3])), np.array([0.0, 0.0, 0.5]))
    turned = T @ make_T(so3_exp(np.radians([10.0, 0.0, 30.0])), np.zeros(3))
    assert twin_by_prior(T, turned, 60.0) is True
    assert twin_by_prior(T @ FLIP, turned, 60.0) is False
    # the prior is 90 degrees from both: neither continues it
    side = T @ make_T(so3_exp(np.radians([0.0, 0.0, 90.0])), np.zeros(3))
    assert twin_by_prior(T, side, 60.0) is None


def _stage_with_frame(
    cache: Path, times_s: tuple[float, ...] = (1.0, 2.0, 5.0)
) -> tuple[GlobalReinit, np.ndarray]:
    st, f = _new_stage(cache)
    for t in (int(round(x * 1e9)) for x in times_s):
        st.process("color", t, Image(f.color, "rgb8"))
        st.process("depth", t, Image(f.depth, "32FC1"))
        st.process("mask", t, Image(f.mask.astype(np.uint8) * 255, "mono8"))
    return st, f.T_C_P


def test_an_undecided_twin_is_flagged_or_decided_by_the_last_trusted_pose(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the frame cannot tell the pose from its twin (the differing pixels are under the hand): without a
    # prior the pose is emitted, flagged undecided (twin 0), where enough of the probe is visible; a track
    # started so gives an undecided prior (continuity, still flagged); the raw pose of the last consistent
    # checks of a decided track, if recent, decides
    import mlrecon.stages.reinit as reinit
    from mlrecon.stages.detect import TWIN_REASON
    from mlrecon.stages.reinit import FLIP
    from mlrecon.track.global_search import SearchResult

    st, T_true = _stage_with_frame(cache)
    st.params["polish_frames"] = 0  # the emitted poses are the search's, unpolished
    st.params["emit_undecided"] = "always"
    logged: list[str] = []
    st.context.log = logged.append

    def answer(T: np.ndarray, visible_px: int) -> None:
        res = SearchResult(T, 0.8, 0.9, 0.9, 1, 0.0, 0.3, (60, visible_px))
        monkeypatch.setattr(reinit, "global_search", lambda *a, **k: res)

    def flag(t: int) -> tuple[Pose, float]:
        out = list(st.process("divergence", t, div))
        return out[0].payload, (out[1].payload.value if len(out) > 1 else float("nan"))

    def consistent(T: np.ndarray) -> None:
        for t in (int(0.33e9), int(0.67e9), int(1e9)):  # three consistent checks in a row: trusted
            st.process("pose", t, Pose(T))
            st.process("divergence", t, ok)

    div = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True, True, "tracker has no pose")
    ok = DivergenceCheck(np.zeros(3), np.zeros(3), 0.01, 0.1, False, True, "consistent")
    answer(T_true @ FLIP, 3)
    monkeypatch.setattr(reinit, "visible_fraction", lambda *a, **k: 0.3)
    assert not _pose(st.process("divergence", int(2e9), div)).valid  # mostly hidden: no pose
    assert st.last_reason == "twin undecided, probe mostly hidden"
    monkeypatch.setattr(reinit, "visible_fraction", lambda *a, **k: 0.9)
    pose, decided = flag(int(2e9))
    assert pose.valid and np.allclose(pose.T, T_true @ FLIP) and decided == 0.0
    emitted = [m for m in logged if "pose emitted with" in m]
    assert len(emitted) == 1 and "twin undecided" in emitted[0]
    assert any(
        "no pose: the 180-degree twin is undecided and under undecided_min_visible" in m for m in logged
    )
    # the track from that pose: its prior keeps the next undecided search on the same twin, still flagged
    consistent(T_true @ FLIP)
    assert st.trusted is not None and st.trusted[2] is False
    answer(T_true, 3)
    pose, decided = flag(int(2e9))
    assert pose.valid and np.allclose(pose.T, T_true @ FLIP, atol=1e-9) and decided == 0.0
    # a frame that decides wins over an undecided prior
    answer(T_true, 50)
    pose, decided = flag(int(2e9))
    assert pose.valid and np.allclose(pose.T, T_true) and decided == 1.0
    # ... and its track is a decided prior: an undecided search takes its twin, decided
    consistent(T_true)
    answer(T_true @ FLIP, 3)
    pose, decided = flag(int(2e9))
    assert pose.valid and np.allclose(pose.T, T_true, atol=1e-9) and decided == 1.0
    assert st.last_reason == "twin by the prior"
    pose, decided = flag(int(5e9))  # 4 s old: too old, flagged again
    assert pose.valid and decided == 0.0
    # a decided twin test against a recent decided prior: no pose (the last pose was flagged, so its
    # track is an undecided prior until a decided pose starts a new one)
    consistent(T_true)
    assert st.trusted is not None and st.trusted[2] is False
    answer(T_true, 50)
    assert flag(int(2e9))[1] == 1.0
    consistent(T_true)
    answer(T_true @ FLIP, 50)
    assert not _pose(st.process("divergence", int(2e9), div)).valid
    assert st.last_reason == "twin against the prior"
    # the detector found the tracked pose to be the twin: the prior is dropped
    st.process(
        "divergence", int(2e9), DivergenceCheck(np.zeros(3), np.zeros(3), 0.0, 0.1, True, True, TWIN_REASON)
    )
    assert st.trusted is None
    # 'symmetric' (the default): an asymmetric mesh whose differing parts are hidden waits for a frame
    # that decides (no pose); one whose view renders the twins the same gets a flagged pose
    st.params["emit_undecided"] = "symmetric"
    answer(T_true @ FLIP, 3)
    assert not _pose(st.process("divergence", int(2e9), div)).valid
    assert st.last_reason == "twin undecided"
    res = SearchResult(T_true, 0.8, 0.9, 0.9, 1, 0.0, float("nan"), (5, 5))
    monkeypatch.setattr(reinit, "global_search", lambda *a, **k: res)
    pose, decided = flag(int(2e9))
    assert pose.valid and decided == 0.0
    st.params["emit_undecided"] = "never"
    assert not _pose(st.process("divergence", int(2e9), div)).valid


def test_a_half_turn_symmetric_mesh_never_decides_its_twin(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a mesh the camera cannot tell from its half-turned copy: said once at setup, every pose flagged
    # (even when the twin test's votes happen to agree), and the detector's twin check is off
    import mlrecon.stages.reinit as reinit
    from mlrecon.render.mesh import make_box, save_stl
    from mlrecon.stages.detect import DivergenceDetector
    from mlrecon.track.global_search import SearchResult

    stl = tmp_path / "box.stl"
    save_stl(stl, make_box((0.04, 0.02, 0.12), (0.0, 0.0, -0.06)))
    settings = {"probe": {"mesh": str(stl), "mesh_frame": "as-is"}}
    logged: list[str] = []
    p = {k: v.default for k, v in GlobalReinit.params.items()}
    ctx = StageContext("reinit", np.random.default_rng(0), settings, cache_dir=tmp_path, log=logged.append)
    st = GlobalReinit(p, ctx)
    st.setup()
    assert st.symmetric and len(logged) == 1 and "looks the same turned 180 deg" in logged[0]
    assert "box.stl" in logged[0] and "colour a marker" in logged[0]
    st.process("calibration", 0, CameraInfo(np.diag([500.0, 500.0, 1.0]), 64, 48))
    for port, img in (
        ("color", Image(np.zeros((48, 64, 3), np.uint8), "rgb8")),
        ("depth", Image(np.ones((48, 64), np.float32), "32FC1")),
        ("mask", Image(np.full((48, 64), 255, np.uint8), "mono8")),
    ):
        st.process(port, 1, img)
    res = SearchResult(np.eye(4), 0.8, 0.9, 0.9, 1, 0.0, 0.5, (60, 50))
    res.twin_votes = [(0.5, 50), (0.4, 50)]
    monkeypatch.setattr(reinit, "global_search", lambda *a, **k: res)
    monkeypatch.setattr(reinit, "visible_fraction", lambda *a, **k: 0.9)
    out = list(st.process("divergence", 1, DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True)))
    assert out[0].payload.valid and out[1].payload.value == 0.0
    d = DivergenceDetector(
        {k: v.default for k, v in DivergenceDetector.params.items()},
        StageContext("detect", np.random.default_rng(0), settings, cache_dir=tmp_path, log=logged.append),
    )
    d.setup()
    assert not d.twin_check and "twin check off" in logged[-1]


def test_a_close_rival_is_overruled_by_the_previous_search(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # one frame does not decide (a rival within min_margin): when the search of the previous check, 1/3 s
    # before, found the same pose, the two frames together do; a different pose, or a search too long ago,
    # does not
    import mlrecon.stages.reinit as reinit
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.track.global_search import SearchResult

    st, T_true = _stage_with_frame(cache, (1.0, 1.33, 1.67, 5.0))
    div = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True, True, "tracker has no pose")
    near = T_true @ make_T(so3_exp(np.radians([0.0, 0.0, 8.0])), np.array([0.004, 0.0, 0.0]))
    far = T_true @ make_T(so3_exp(np.radians([0.0, 0.0, 40.0])), np.zeros(3))

    def answer(T: np.ndarray) -> None:
        res = SearchResult(T, 0.8, 0.9, 0.9, 1, 0.78, 0.3, (60, 50))
        monkeypatch.setattr(reinit, "global_search", lambda *a, **k: res)

    answer(near)
    assert not _pose(st.process("divergence", int(1e9), div)).valid  # alone: too close to call
    answer(T_true)
    out = _pose(st.process("divergence", int(1.33e9), div))
    assert out.valid and st.last_reason == "rival, but the previous search agrees"
    answer(far)
    assert not _pose(st.process("divergence", int(1.67e9), div)).valid  # disagrees with T_true
    answer(far)
    assert not _pose(st.process("divergence", int(5e9), div)).valid  # 3 s after: too long ago


def test_polish_turns_a_pose_back_about_the_probe_axis(cache: Path) -> None:
    # the search's depth-only refinement leaves a pose a few degrees off about the probe axis; the tracker's
    # region term on the same frame turns it back; a polish that moves too far is dropped
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.track.global_search import polish

    vm = cached_view_model(make_linear_probe(), cache, n_views=500)
    sc = TestScene(hand=False)
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.1, 0.2, 0.3])), np.random.default_rng(0))
    off = f.T_C_P @ make_T(so3_exp(np.radians([0.0, 0.0, 6.0])), np.zeros(3))

    def deg(T: np.ndarray) -> float:
        return float(np.degrees(rotation_angle(T[:3, :3].T @ f.T_C_P[:3, :3])))

    T, moved = polish(vm, sc.K, off, f.color, f.depth)
    assert moved and deg(T) < 3.0 and np.linalg.norm(T[:3, 3] - f.T_C_P[:3, 3]) < 0.003
    T, moved = polish(vm, sc.K, off, f.color, f.depth, max_deg=0.5)
    assert not moved and np.array_equal(T, off)


def test_a_track_started_undecided_is_decided_when_its_twin_test_wins(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a flagged track of an asymmetric mesh: once the tracked pose beats its twin at two consistent checks
    # in a row (the ridge came into view), the track is decided (twin 1) and so is its prior; the twin of
    # the truth never is
    import mlrecon.stages.reinit as reinit
    from mlrecon.stages.reinit import FLIP
    from mlrecon.track.global_search import SearchResult

    div = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True, True, "tracker has no pose")
    ok = DivergenceCheck(np.zeros(3), np.zeros(3), 0.01, 0.1, False, True, "consistent")
    for raw, decided in ((0, True), (1, False)):
        st, T_true = _stage_with_frame(cache, (1.0, 1.33, 1.67, 2.0))
        st.params["polish_frames"] = 0
        st.params["emit_undecided"] = "always"
        T_raw = T_true @ FLIP if raw else T_true
        res = SearchResult(T_raw, 0.8, 0.9, 0.9, 1, 0.0, 0.3, (60, 3))  # the ridge hidden at the search
        monkeypatch.setattr(reinit, "global_search", lambda *a, r=res, **k: r)
        monkeypatch.setattr(reinit, "visible_fraction", lambda *a, **k: 0.9)
        out = list(st.process("divergence", int(1e9), div))
        assert out[1].payload.value == 0.0
        flags = []
        for t in (int(1.33e9), int(1.67e9), int(2e9)):
            st.process("pose", t, Pose(T_raw))
            flags += [o.payload.value for o in st.process("divergence", t, ok) if o.port == "twin"]
        assert flags == ([1.0] if decided else [])
        assert st.track_decided is decided and st.trusted is not None and st.trusted[2] is decided


def test_a_polish_that_lowers_the_rendered_score_is_dropped(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the polish's region term can be dragged by the hand: a polished pose that renders worse than the
    # search's pose is not emitted; one that renders as well or better is
    import mlrecon.stages.reinit as reinit
    from mlrecon.geometry.transforms import make_T, so3_exp
    from mlrecon.track.global_search import SearchResult

    st, T_true = _stage_with_frame(cache)
    st.params["polish_frames"] = 3
    turned = T_true @ make_T(so3_exp(np.radians([0.0, 0.0, 8.0])), np.array([0.003, 0.0, 0.0]))
    div = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True, True, "tracker has no pose")
    monkeypatch.setattr(reinit, "visible_fraction", lambda *a, **k: 0.9)
    for search, polished, emitted in ((T_true, turned, T_true), (turned, T_true, T_true)):
        res = SearchResult(search, 0.8, 0.9, 0.9, 1, 0.0, 0.3, (60, 50))
        monkeypatch.setattr(reinit, "global_search", lambda *a, r=res, **k: r)
        monkeypatch.setattr(reinit, "polish", lambda *a, X=polished, **k: (X, True))
        pose = _pose(st.process("divergence", int(1e9), div))
        assert np.allclose(pose.T, emitted) and st.last_polished == (emitted is polished)


def test_unanimous_votes_decide_the_twin_on_a_dozen_visible_pixels(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # at re-entry (a development out-of-view scan) the first right search saw 15 differing pixels, and
    # all five votes picked the same twin by 0.5-0.6: decided by the default twin_min_pixels (12; was
    # 20); under 12 it stays undecided, and so does a split vote on many pixels, and a lone vote under
    # twin_single_min_pixels (20)
    import mlrecon.stages.reinit as reinit
    from mlrecon.track.global_search import SearchResult

    st, T_true = _stage_with_frame(cache)
    div = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True, True, "tracker has no pose")

    def search(visible_px: int, votes: list[tuple[float, int]]) -> Pose:
        res = SearchResult(T_true, 0.7, 0.9, 0.9, 1, 0.5, min(v for v, _n in votes), (67, visible_px))
        res.twin_votes = votes
        monkeypatch.setattr(reinit, "global_search", lambda *a, **k: res)
        return _pose(st.process("divergence", int(2e9), div))

    assert search(15, [(0.64, 15), (0.52, 25), (0.62, 19), (0.55, 18), (0.56, 19)]).valid
    assert st.last_reason == "accepted"
    assert not search(9, [(0.64, 9), (0.52, 25), (0.62, 19)]).valid
    assert st.last_reason == "twin undecided"
    assert not search(40, [(0.6, 40), (-0.3, 35)]).valid
    # one vote that counts (the others see under 10 pixels and abstain) is the single test: it needs 20
    # (a development back-and-forth scan: 12 pixels, margin 0.27, the wrong twin)
    assert not search(12, [(0.27, 12), (0.0, 0), (-0.08, 4), (0.0, 0)]).valid
    assert st.last_reason == "twin undecided"
    assert search(24, [(0.27, 24), (0.0, 0), (-0.08, 4)]).valid
