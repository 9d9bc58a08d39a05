"""ICG tracker: Jacobians against finite differences, the contour posterior, the view-model cache, and
tracking a synthetic sweep (accuracy) and a vanished probe (lost, no exception)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from mlrecon.geometry.transforms import make_T, rotation_angle, se3_exp, so3_exp
from mlrecon.render.mesh import make_box
from mlrecon.track.icg import (
    ICGConfig,
    ICGTracker,
    centred_deviation,
    centred_step,
    contour_posterior,
    depth_system,
    line_pixels,
    projection_jacobian,
    region_weights,
)
from mlrecon.track.projection import splat_depth
from mlrecon.track.testscene import TestScene, cover_probe
from mlrecon.track.view_model import cached_view_model, view_model_key


def test_depth_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(0, 0.05, (5, 3)) + [0, 0, 0.5]
    n = rng.normal(size=(5, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = p + rng.normal(0, 0.003, (5, 3))
    H, g = depth_system(p, n, q, sigma=1.0)
    J = np.hstack([n, np.cross(q, n)])
    r0 = np.sum(n * (p - q), axis=1)
    eps = 1e-7
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        T = se3_exp(xi)
        p1 = p @ T[:3, :3].T + T[:3, 3]
        n1 = n @ T[:3, :3].T
        r1 = np.sum(n1 * (p1 - q), axis=1)
        assert (r1 - r0) / eps == pytest.approx(J[:, k], abs=1e-5)
    assert g == pytest.approx(J.T @ r0)
    assert H == pytest.approx(J.T @ J)


def test_projection_jacobian_matches_finite_differences() -> None:
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    p = np.array([[0.03, -0.02, 0.45], [-0.1, 0.05, 0.7]])
    J = projection_jacobian(K, p)

    def proj(x: np.ndarray) -> np.ndarray:
        uvw = x @ K.T
        return uvw[:, :2] / uvw[:, 2:]

    eps = 1e-7
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        T = se3_exp(xi)
        d = (proj(p @ T[:3, :3].T + T[:3, 3]) - proj(p)) / eps
        assert d == pytest.approx(J[:, :, k], abs=1e-3)


def test_contour_posterior_finds_a_step() -> None:
    half = 8
    s = np.arange(-half, half + 1)
    pf = np.where(s < 3, 0.95, 0.05)[None, :]  # foreground until +2.5 px (contour 3 px outwards)
    mean, var = contour_posterior(pf.astype(float), 1.0)
    assert mean[0] == pytest.approx(2.5, abs=0.3)
    assert var[0] < 1.0
    flat = np.full((1, 2 * half + 1), 0.5)
    _, var_flat = contour_posterior(flat, 1.0)
    assert var_flat[0] > 10 * var[0]


def test_view_model_cache(tmp_path: Path) -> None:
    box = make_box((0.05, 0.03, 0.1))
    vm = cached_view_model(box, tmp_path, n_views=24, n_surface=40, n_contour=40)
    files = list((tmp_path / "view_models").glob("*.npz"))
    assert len(files) == 1 and files[0].stem == vm.key
    again = cached_view_model(box, tmp_path, n_views=24, n_surface=40, n_contour=40)
    assert np.array_equal(again.surface_points, vm.surface_points)
    assert view_model_key(box, n_views=24) != view_model_key(make_box((0.05, 0.03, 0.11)), n_views=24)
    # surface normals face the view, contour normals are orthogonal to it, points lie on the box surface
    assert np.mean(np.sum(vm.surface_normals * vm.directions[:, None], -1) > 0) > 0.98
    on_face = np.isclose(np.abs(vm.surface_points), [0.025, 0.015, 0.05], atol=1e-3).any(axis=-1)
    assert on_face.mean() > 0.97


def test_tracks_a_synthetic_sweep(probe_vm) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(1)
    sc = TestScene()
    frames = [sc.render(T, rng) for T in sc.sweep(25, rng, length_m=0.08)]
    tr = ICGTracker(probe_vm, sc.K, ICGConfig())
    # start 4 mm / 3 degrees off the truth (in the probe frame)
    tr.reset(frames[0].T_C_P @ se3_exp(np.array([0.003, -0.002, 0.002, 0.03, -0.03, 0.03])), frames[0].color)
    e, a = [], []
    for f in frames[1:]:
        r = tr.track(f.color, f.depth)
        assert r.valid
        e.append(np.linalg.norm(r.T[:3, 3] - f.T_C_P[:3, 3]))
        a.append(np.degrees(rotation_angle(r.T[:3, :3].T @ f.T_C_P[:3, :3])))
    assert np.mean(e[5:]) < 1.5e-3
    assert np.mean(a[5:]) < 1.0


def test_lost_when_probe_vanishes(probe_vm) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(2)
    sc = TestScene()
    T_W_P = sc.probe_pose_W(0.0, 0.0)
    f = sc.render(T_W_P, rng)
    tr = ICGTracker(probe_vm, sc.K)
    tr.reset(f.T_C_P, f.color)
    assert tr.track(f.color, f.depth).valid
    empty = np.zeros_like(f.depth)
    r = tr.track(f.color, empty)  # no valid depth at all
    assert not r.valid and not tr.tracking
    assert not tr.track(f.color, f.depth).valid  # stays lost until reset
    # probe moved 10 cm away between frames: lost, not a wrong valid pose
    tr.reset(f.T_C_P, f.color)
    g = sc.render(sc.probe_pose_W(0.1, 0.0), rng)
    r2 = tr.track(g.color, g.depth)
    if r2.valid:
        assert np.linalg.norm(r2.T[:3, 3] - g.T_C_P[:3, 3]) < 0.01


def test_centred_twist_is_the_adjoint() -> None:
    rng = np.random.default_rng(3)
    T = se3_exp(rng.normal(0, [0.1, 0.1, 0.1, 1.0, 1.0, 1.0])) @ se3_exp(np.array([0, 0, 0.5, 0, 0, 0]))
    c = np.array([0.004, -0.003, -0.06])
    d = rng.normal(0, [0.002, 0.002, 0.002, 0.05, 0.05, 0.05])
    Tc, Tci = np.eye(4), np.eye(4)
    Tc[:3, 3], Tci[:3, 3] = c, -c
    assert centred_step(T, d, c) == pytest.approx(T @ Tc @ se3_exp(d) @ Tci, abs=1e-12)
    # a pure rotation about the centre leaves the centre in place; the deviation gives back the twist
    rot = np.array([0, 0, 0, 0.0, 0.0, 0.3])
    T2 = centred_step(T, rot, c)
    assert T2[:3, :3] @ c + T2[:3, 3] == pytest.approx(T[:3, :3] @ c + T[:3, 3], abs=1e-12)
    assert centred_deviation(T2, T, c) == pytest.approx(rot, abs=1e-12)
    shift = np.array([0.01, -0.02, 0.005, 0, 0, 0])
    assert centred_deviation(centred_step(T, shift, c), T, c) == pytest.approx(shift, abs=1e-12)
    for angle in (1e-9, 0.01, 1.0, 3.0, np.pi - 1e-4):  # the closed-form rotation vector, up to a half turn
        w = angle * np.array([0.6, -0.48, 0.64])
        dev = centred_deviation(centred_step(T, np.r_[0, 0, 0, w], c), T, c)
        assert dev[3:] == pytest.approx(w, abs=1e-8)


def test_a_probe_three_quarters_hidden_stays_tracked(probe_vm) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(4)
    sc = TestScene(hand=False)  # the occluder below is the hand
    frames, vis = [], []
    for T in sc.sweep(12, rng, length_m=0.012):
        f, v = cover_probe(sc.render(T, rng), sc.K, 0.75, rim=1)
        frames.append(f)
        vis.append(v)
    assert max(vis) < 0.26  # three quarters of the probe hidden
    # cover_probe's cover has the probe's own outline (plus a pixel): the region term's lines that cross
    # it follow that outline, which a real hand's does not have and drop_occluded_lines drops; this test is
    # about the support rule and the depth term
    cfg = ICGConfig(
        motion_filter=True, min_support_fraction=0.08, occlusion_m=0.01, drop_occluded_lines=False
    )
    tr = ICGTracker(probe_vm, sc.K, cfg)
    tr.reset(frames[0].T_C_P, frames[0].color)
    for f in frames[1:]:
        r = tr.track(f.color, f.depth)
        # valid although most points are hidden (judged over all points, the support would be under 25 %)
        assert r.valid and r.occluded_fraction > 0.6
        assert np.linalg.norm(r.T[:3, 3] - f.T_C_P[:3, 3]) < 1.5e-3
        assert np.degrees(rotation_angle(r.T[:3, :3].T @ f.T_C_P[:3, :3])) < 1.5


def test_a_probe_covered_completely_is_lost(probe_vm) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(5)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0), rng)
    tr = ICGTracker(probe_vm, sc.K, ICGConfig(min_support_fraction=0.08))
    tr.reset(f.T_C_P, f.color)
    assert tr.track(f.color, f.depth).valid
    covered = sc.render(sc.probe_pose_W(0.0, 0.0), rng, occluder=True)  # a sheet between camera and probe
    r = tr.track(covered.color, covered.depth)
    assert not r.valid and not tr.tracking
    # 97 % hidden: too little left to vouch for the pose
    tr.reset(f.T_C_P, f.color)
    g, vis = cover_probe(f, sc.K, 0.97, rim=1)
    assert vis < 0.05
    assert not tr.track(g.color, g.depth).valid


def test_motion_filter_follows_a_twist_about_the_axis(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """A probe turning about its long axis at 60 deg/s with three quarters of it hidden: the filter learns
    the turn rate and the pose stays within 1.5 degrees."""
    rng = np.random.default_rng(6)
    sc = TestScene(hand=False)
    base = sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.15, 0.0]))
    turn = [make_T(so3_exp(np.array([0.0, 0.0, np.radians(2.0 * k)])), np.zeros(3)) for k in range(16)]
    frames = [cover_probe(sc.render(base @ R, rng), sc.K, 0.75, rim=1)[0] for R in turn]
    cfg = ICGConfig(  # drop_occluded_lines off: see test_a_probe_three_quarters_hidden_stays_tracked
        motion_filter=True, min_support_fraction=0.08, occlusion_m=0.01, drop_occluded_lines=False
    )
    tr = ICGTracker(probe_vm, sc.K, cfg)
    tr.reset(frames[0].T_C_P, frames[0].color)
    for f in frames[1:]:
        r = tr.track(f.color, f.depth, dt=1.0 / 30.0)
        assert r.valid
        assert np.degrees(rotation_angle(r.T[:3, :3].T @ f.T_C_P[:3, :3])) < 1.5
    # the velocity is a twist in model axes: 60 deg/s about z
    assert np.degrees(tr.velocity[5]) == pytest.approx(60.0, abs=8.0)
    assert np.degrees(np.linalg.norm(tr.velocity[3:5])) < 8.0
    tr.forget_motion()
    assert not np.any(tr.velocity)


def test_splat_depth_averages_the_points_near_each_pixel() -> None:
    K = np.array([[500.0, 0, 50], [0, 500.0, 40], [0, 0, 1]])
    p = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.4], [0.02, 0.01, 0.5]])
    z, (r0, c0) = splat_depth(p, K, (80, 100), 2)
    # the first two share pixel (50, 40): their mean, whatever the order
    assert z[40 - r0, 50 - c0] == pytest.approx(0.45)
    z2, o2 = splat_depth(p[::-1], K, (80, 100), 2)
    assert o2 == (r0, c0) and np.allclose(z, z2, equal_nan=True)
    # the third one (pixel (70, 50)) alone fills its 5 x 5 square, and its 9 x 9 one where nothing else does
    assert np.allclose(z[50 - r0 - 2 : 50 - r0 + 3, 70 - c0 - 2 : 70 - c0 + 3], 0.5)
    assert z[50 - r0, 70 - c0 + 4] == pytest.approx(0.5)
    assert np.isinf(z[45 - r0, 60 - c0])  # 10 pixels from every point
    empty, _ = splat_depth(np.zeros((0, 3)), K, (80, 100), 2)
    assert empty.size == 0


def test_region_lines_across_a_finger_are_dropped(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """A finger over the probe, just inside one edge of its silhouette: counted as background, its skin
    pulls the contour inwards on that side; with ``drop_occluded_lines`` those lines are dropped and the
    ones left are unbiased."""
    rng = np.random.default_rng(7)
    sc = TestScene(hand=False)
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.2, 0.0])), rng)
    vv, uu = np.nonzero(f.mask)
    # the finger: probe pixels 2-9 px inside the silhouette, on one side of its axis, in an axial band
    inner = ndimage.distance_transform_edt(f.mask)
    a_u, a_v = np.mean(uu), np.mean(vv)
    d_u, d_v = np.linalg.svd(np.column_stack([uu - a_u, vv - a_v]), full_matrices=False)[2]
    along = (uu - a_u) * d_u[0] + (vv - a_v) * d_u[1]
    side = (uu - a_u) * d_v[0] + (vv - a_v) * d_v[1]
    sel = (inner[vv, uu] >= 2) & (inner[vv, uu] <= 9) & (side > 0) & (np.abs(along) < 0.25 * np.ptp(along))
    finger = np.zeros_like(f.mask)
    finger[vv[sel], uu[sel]] = True
    assert finger.sum() > 50
    color, depth = f.color.copy(), f.depth.copy()
    color[finger] = (214, 160, 128)
    depth[finger] -= 0.02
    cfg = ICGConfig(occlusion_m=0.01, motion_filter=True)
    result = {}
    for drop in (False, True):
        tr = ICGTracker(probe_vm, sc.K, dataclasses.replace(cfg, drop_occluded_lines=drop))
        tr.reset(f.T_C_P, f.color)  # histograms from the frame without the finger
        sp, _sn, cp, cn = tr._view_points(f.T_C_P)
        c, e, mean, _var, ok, _n = tr._region_system(color, cp, cn, 1.0, depth, sp)
        ui, vi, inside = line_pixels(c, e, cfg.line_half, 1.0, depth.shape)
        near = np.abs(np.arange(-cfg.line_half, cfg.line_half + 1)) <= cfg.occluder_reach_px
        crosses = np.any(finger[vi, ui] & inside & near, axis=1)
        result[drop] = (mean, ok, crosses)
    mean, ok, crosses = result[False]
    assert np.sum(ok & crosses) >= 5
    assert np.mean(mean[ok & crosses]) < -1.0  # pulled inwards
    mean_d, ok_d, crosses_d = result[True]
    assert not np.any(ok_d & crosses_d)
    assert abs(np.median(mean_d[ok_d])) < 0.5 and np.sum(ok_d) > 0.5 * np.sum(ok)


def test_region_weights_are_a_cauchy_kernel_in_line_deviations() -> None:
    var = np.array([1.0, 4.0, 4.0, 1.0])
    w = 0.2 / var
    r = np.array([0.0, 2.0, 6.0, 5.0])  # 0, 1, 3 and 5 of each line's standard deviations
    rw = region_weights(r, w, 0.2, 1.0)
    assert rw == pytest.approx(w / np.array([1.0, 2.0, 10.0, 26.0]))
    assert region_weights(r, w, 0.2, 0.0) is w


def test_robust_region_lines_ignore_an_outline_beside_the_probe(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """Something the colour model calls probe just outside one edge (the hand's outline around the
    probe): the lines on that side find their contour up to 6 px out and pull the pose sideways; with
    ``region_robust_c`` those lines weigh little and the pose stays. On the clean frame both agree."""
    rng = np.random.default_rng(7)
    sc = TestScene(hand=False)
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.2, 0.0])), rng)
    vv, uu = np.nonzero(f.mask)
    outside = ndimage.distance_transform_edt(~f.mask)
    a_u, a_v = np.mean(uu), np.mean(vv)
    d_u, d_v = np.linalg.svd(np.column_stack([uu - a_u, vv - a_v]), full_matrices=False)[2]
    V, U = np.mgrid[: f.mask.shape[0], : f.mask.shape[1]]
    along = (U - a_u) * d_u[0] + (V - a_v) * d_u[1]
    side = (U - a_u) * d_v[0] + (V - a_v) * d_v[1]
    length = np.ptp((uu - a_u) * d_u[0] + (vv - a_v) * d_u[1])
    band = (outside >= 1) & (outside <= 6) & (side > 0) & (np.abs(along) < 0.3 * length)
    assert band.sum() > 300
    color = f.color.copy()
    color[band] = np.median(f.color[f.mask], axis=0)
    moved = {}
    for c in (0.0, 1.0, 2.0):
        for name, img in (("band", color), ("clean", f.color)):
            tr = ICGTracker(probe_vm, sc.K, ICGConfig(occlusion_m=0.01, region_robust_c=c))
            tr.reset(f.T_C_P, f.color)
            res = tr.track(img, f.depth, 1 / 30)
            moved[c, name] = float(np.linalg.norm(centred_deviation(res.T, f.T_C_P, probe_vm.center)[:3]))
    assert moved[0.0, "band"] > 0.0008  # about 1.5 mm
    assert moved[1.0, "band"] < 0.2 * moved[0.0, "band"]  # about a tenth
    assert moved[2.0, "band"] < 0.4 * moved[0.0, "band"]  # about a quarter (the stage's default)
    assert max(moved[c, "clean"] for c in (0.0, 1.0, 2.0)) < 0.0003


def test_contour_points_from_a_finer_rendering_lie_nearer_the_silhouette(tmp_path: Path) -> None:
    """The view model's contour points are as exact as the pixel of the rendering they are sampled from;
    ``contour_refined_view_model`` takes them from a finer one (and keeps the surface points)."""
    from mlrecon.render.mesh import make_linear_probe
    from mlrecon.render.rasterizer import render
    from mlrecon.stages.track import contour_refined_view_model
    from mlrecon.track.view_model import view_pose

    mesh = make_linear_probe()
    coarse = contour_refined_view_model(mesh, tmp_path, 8, 200, 240)
    fine = contour_refined_view_model(mesh, tmp_path, 8, 200, 480)
    assert np.array_equal(fine.surface_points, coarse.surface_points)
    assert np.array_equal(fine.directions, coarse.directions)
    # each view's silhouette at 6 times the coarse resolution, seen from that view's own camera
    size = 1440
    f = 0.8 * size * 0.5 / float(np.linalg.norm(coarse.bbox_dims))
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    err = {240: [], 480: []}
    for i, d in enumerate(coarse.directions):
        T = view_pose(d, coarse.center, 0.5)
        m = render(mesh, T, K, size, size).mask
        # distance of each pixel to the silhouette's edge, pixels
        dist = np.where(m, ndimage.distance_transform_edt(m), ndimage.distance_transform_edt(~m)) - 0.5
        for res, vm in ((240, coarse), (480, fine)):
            p = vm.contour_points[i] @ T[:3, :3].T + T[:3, 3]
            uv = np.rint(p[:, :2] / p[:, 2:] * f + (size - 1) / 2).astype(int)
            err[res].append(dist[uv[:, 1], uv[:, 0]] / f * 0.5 * 1e3)  # mm at the virtual camera's distance
    e240, e480 = np.mean(np.concatenate(err[240])), np.mean(np.concatenate(err[480]))
    assert e480 < 0.6 * e240  # about 0.11 against 0.22 mm
    assert e480 < 0.15


def test_the_stage_caps_the_region_terms_line_spacing(tmp_path: Path) -> None:
    """``track.icg``'s ``region_max_scale_px`` caps the passes' sample spacings (4, 2, 1, 1 px), and its
    ``region_robust_c`` reaches the tracker's configuration."""
    from mlrecon.runtime.stage import StageContext
    from mlrecon.stages.track import ICGTrackStage

    def cfg(**params: object) -> ICGConfig:
        p = {k: v.default for k, v in ICGTrackStage.params.items()} | {"n_views": 20, "n_points": 20}
        st = ICGTrackStage(p | params, StageContext("track", np.random.default_rng(0), cache_dir=tmp_path))
        st.setup()
        return st.cfg

    assert cfg().region_scales_px == (2.0, 2.0, 1.0, 1.0)
    assert cfg(region_max_scale_px=4.0).region_scales_px == ICGConfig().region_scales_px
    # and passes its robust kernel on (off in ICGConfig itself, which the global search uses)
    assert cfg().region_robust_c == 2.0 and cfg(region_robust_c=0.0).region_robust_c == 0.0
    assert ICGConfig().region_robust_c == 0.0


def test_the_stage_follows_a_probe_shaken_back_and_forth(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """A probe shaken 40 mm either way at 3 Hz (0.75 m/s, 14 m/s^2 at the turns: a quick jerk of a hand):
    with the stage's motion filter the turns are manoeuvres, tracked again with the filter loosened, and
    the track follows every frame; without that (a hand's acceleration taken as 1 m/s^2 throughout) the
    velocity lags behind the first turn and the track is lost. Scanning steadily, nothing is redone."""
    from mlrecon.stages.track import ICGTrackStage, icg_config

    rng = np.random.default_rng(3)
    sc = TestScene()
    t = np.arange(30) / 30.0
    poses = [sc.probe_pose_W(0.04 * np.cos(6 * np.pi * ti), 0.0, np.array([0.0, 0.15, 0.0])) for ti in t]
    frames = [sc.render(T, rng) for T in poses]
    steady = [sc.render(T, rng) for T in sc.sweep(15, rng, length_m=0.02)]
    pv = {k: p.default for k, p in ICGTrackStage.params.items()}
    worst, redone = {}, {}
    for gate in (float(pv["manoeuvre_gate_m"]), 0.0):
        tr = ICGTracker(probe_vm, sc.K, icg_config({**pv, "manoeuvre_gate_m": gate}))
        tr.reset(frames[0].T_C_P, frames[0].color, frames[0].depth)
        e = []
        for f in frames[1:]:
            r = tr.track(f.color, f.depth, dt=1.0 / 30.0)
            e.append(float(np.linalg.norm(r.T[:3, 3] - f.T_C_P[:3, 3])) if r.valid else np.inf)
        worst[gate], redone[gate] = max(e), tr.manoeuvres
    assert worst[float(pv["manoeuvre_gate_m"])] < 0.002 and redone[float(pv["manoeuvre_gate_m"])] > 0
    assert worst[0.0] > 0.01 and redone[0.0] == 0
    tr = ICGTracker(probe_vm, sc.K, icg_config(pv))
    tr.reset(steady[0].T_C_P, steady[0].color, steady[0].depth)
    for f in steady[1:]:
        assert tr.track(f.color, f.depth, dt=1.0 / 30.0).valid
    assert tr.manoeuvres == 0
