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
    assert len(out) == 1 and out[0].log_time_ns == 1 and isinstance(out[0].payload, Pose)
    assert out[0].payload.valid
    assert np.linalg.norm(out[0].payload.T[:3, 3] - f.T_C_P[:3, 3]) < 0.01
    # an empty mask: a missing pose, no exception
    out2 = list(st.process("divergence", 2, chk))
    assert len(out2) == 1 and not out2[0].payload.valid
    # a check with no frame buffered at its time
    assert not list(st.process("divergence", 99, chk))[0].payload.valid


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

    p = {k: v.default for k, v in GlobalReinit.params.items()}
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
            reinit, "global_search", lambda *a, s=score, r=rival, **k: SearchResult(T, s, 0.9, 0.9, 1, r)
        )
        out = list(st.process("divergence", 1, chk))
        assert len(out) == 1 and out[0].payload.valid == valid, (score, rival)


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
    assert twin_decided(res(float("nan"), (3, 0)), 0.1, 10)  # a symmetric mesh: nothing to decide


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


def test_an_undecided_twin_is_decided_by_the_last_trusted_pose(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the frame cannot tell the pose from its twin (the differing pixels are under the hand): the raw pose
    # of the last consistent check, if recent, decides; without it, or too old, no pose
    import mlrecon.stages.reinit as reinit
    from mlrecon.stages.detect import TWIN_REASON
    from mlrecon.stages.reinit import FLIP
    from mlrecon.track.global_search import SearchResult

    st, T_true = _stage_with_frame(cache)
    undecided = SearchResult(T_true @ FLIP, 0.8, 0.9, 0.9, 1, 0.0, 0.3, (60, 3))
    monkeypatch.setattr(reinit, "global_search", lambda *a, **k: undecided)
    div = DivergenceCheck(np.zeros(3), np.zeros(3), 0.2, 0.1, True, True, "tracker has no pose")
    ok = DivergenceCheck(np.zeros(3), np.zeros(3), 0.01, 0.1, False, True, "consistent")
    assert not list(st.process("divergence", int(2e9), div))[0].payload.valid  # no prior yet
    st.process("pose", int(1e9), Pose(T_true))
    st.process("divergence", int(1e9), ok)  # one consistent check (e.g. right after a re-init): not trusted
    assert st.trusted is None and not list(st.process("divergence", int(2e9), div))[0].payload.valid
    for t in (int(0.33e9), int(0.67e9), int(1e9)):  # three consistent checks in a row: trusted
        st.process("pose", t, Pose(T_true))
        st.process("divergence", t, ok)
    out = list(st.process("divergence", int(2e9), div))[0].payload
    assert out.valid and np.allclose(out.T, T_true, atol=1e-9) and st.last_reason == "twin by the prior"
    assert not list(st.process("divergence", int(5e9), div))[0].payload.valid  # 4 s old: too old
    # a decided twin test against a recent prior: no pose
    decided = SearchResult(T_true @ FLIP, 0.8, 0.9, 0.9, 1, 0.0, 0.3, (60, 50))
    monkeypatch.setattr(reinit, "global_search", lambda *a, **k: decided)
    assert not list(st.process("divergence", int(2e9), div))[0].payload.valid
    assert st.last_reason == "twin against the prior"
    # the detector found the tracked pose to be the twin: the prior is dropped
    st.process(
        "divergence", int(2e9), DivergenceCheck(np.zeros(3), np.zeros(3), 0.0, 0.1, True, True, TWIN_REASON)
    )
    assert st.trusted is None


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
    assert not list(st.process("divergence", int(1e9), div))[0].payload.valid  # alone: too close to call
    answer(T_true)
    out = list(st.process("divergence", int(1.33e9), div))[0].payload
    assert out.valid and st.last_reason == "rival, but the previous search agrees"
    answer(far)
    assert not list(st.process("divergence", int(1.67e9), div))[0].payload.valid  # disagrees with T_true
    answer(far)
    assert not list(st.process("divergence", int(5e9), div))[0].payload.valid  # 3 s after: too long ago
