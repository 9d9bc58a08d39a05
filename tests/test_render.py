"""Rasterizer and mesh tests: depth against Moller-Trumbore ray casting, STL round trips, probe frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file

from mlrecon.errors import UserError
from mlrecon.geometry.transforms import invert, make_T, so3_exp
from mlrecon.render.mesh import (
    Mesh,
    bounding_box_dims,
    half_turn_axis,
    load_stl,
    make_box,
    make_convex_probe,
    make_frustum,
    make_linear_probe,
    merge,
    probe_frame_from_mesh,
    save_stl,
)
from mlrecon.render.rasterizer import composite, render, render_scene
from mlrecon.render.raycast import camera_rays, ray_triangle_intersect

K = np.array([[570.0, 0.0, 319.5], [0.0, 570.0, 239.5], [0.0, 0.0, 1.0]])


def signed_volume(m: Mesh) -> float:
    t = m.triangles
    return float(np.sum(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2]))) / 6.0)


def random_pose(rng: np.random.Generator, z: float) -> np.ndarray:
    w = rng.normal(size=3)
    w *= rng.uniform(0, np.pi) / np.linalg.norm(w)
    return make_T(so3_exp(w), np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), z]))


def check_depth_against_rays(mesh: Mesh, T: np.ndarray, w: int, h: int, n: int, seed: int) -> int:
    r = render(mesh, T, K, w, h)
    rng = np.random.default_rng(seed)
    vs, us = np.nonzero(r.mask)
    assert len(us) > 50, "the mesh should be visible"
    pick = rng.choice(len(us), min(n, len(us)), replace=False)
    # Half the samples inside the mask, half anywhere (tests the empty pixels too).
    au, av = rng.integers(0, w, n), rng.integers(0, h, n)
    u = np.concatenate([us[pick], au])
    v = np.concatenate([vs[pick], av])
    vm = mesh.vertices @ T[:3, :3].T + T[:3, 3]
    t, _ = ray_triangle_intersect(np.zeros((len(u), 3)), camera_rays(K, u, v), vm[mesh.faces])
    d = r.depth[v, u].astype(float)
    hit = np.isfinite(t)
    # Pixels whose centre lies exactly on a silhouette edge can disagree; allow a handful.
    disagree = hit != (d > 0)
    assert disagree.sum() <= max(2, len(u) // 200)
    both = hit & (d > 0)
    assert np.max(np.abs(t[both] - d[both])) < 1e-4  # 0.1 mm
    return int(both.sum())


def test_depth_matches_ray_casting_default_probe() -> None:
    rng = np.random.default_rng(7)
    probe = make_linear_probe()
    for _ in range(4):
        assert (
            check_depth_against_rays(probe, random_pose(rng, rng.uniform(0.3, 0.8)), 640, 480, 300, 1) > 100
        )


def test_depth_matches_ray_casting_l14_5() -> None:
    mesh = load_stl(plus_file("Probe_L14-5_38_lowres.stl"))
    mesh = mesh.transformed(invert(probe_frame_from_mesh(mesh)))
    rng = np.random.default_rng(3)
    check_depth_against_rays(mesh, random_pose(rng, 0.45), 320, 240, 200, 2)


def test_zbuffer_nearest_wins_and_ids() -> None:
    near = make_box((0.05, 0.05, 0.01))
    far = make_box((0.2, 0.2, 0.01))
    r = render_scene(
        [
            (far, make_T(np.eye(3), [0, 0, 0.6]), (0, 0, 255)),
            (near, make_T(np.eye(3), [0, 0, 0.4]), (255, 0, 0)),
        ],
        K,
        640,
        480,
    )
    c = (240, 320)
    assert r.object_id[c] == 1 and abs(r.depth[c] - 0.395) < 1e-6
    assert r.color[c][0] > 200 and r.color[c][2] == 0
    assert r.object_id[240, 380] == 0 and abs(r.depth[240, 380] - 0.595) < 1e-6
    assert not r.mask[0, 0] and r.depth[0, 0] == 0 and r.face_id[0, 0] == -1
    # The normals face the camera (negative z in the camera frame for a plane facing it).
    assert r.normals[c][2] < -0.99
    # Same result when the objects are listed the other way round.
    r2 = render_scene(
        [
            (near, make_T(np.eye(3), [0, 0, 0.4]), (255, 0, 0)),
            (far, make_T(np.eye(3), [0, 0, 0.6]), (0, 0, 255)),
        ],
        K,
        640,
        480,
    )
    assert np.array_equal(r.depth, r2.depth)


def test_composite_equals_joint_render() -> None:
    rng = np.random.default_rng(5)
    probe = make_linear_probe()
    table = make_box((0.6, 0.6, 0.02))
    Tt = make_T(np.eye(3), [0, 0, 0.7])
    Tp = random_pose(rng, 0.5)
    joint = render_scene([(table, Tt, (100, 80, 60)), (probe, Tp, None)], K, 320, 240)
    base = render_scene([(table, Tt, (100, 80, 60))], K, 320, 240)
    over = render_scene([(probe, Tp, None)], K, 320, 240)
    comp = composite(base, over, object_offset=1)
    assert np.array_equal(joint.depth, comp.depth)
    assert np.array_equal(joint.object_id, comp.object_id)
    assert np.array_equal(joint.color, comp.color)


def test_crop_is_shifted_principal_point() -> None:
    probe = make_linear_probe()
    T = make_T(so3_exp(np.array([2.8, 0.2, 0.1])), np.array([0.0, 0.0, 0.5]))
    full = render(probe, T, K, 640, 480)
    u0, v0 = 250, 160
    Kc = K.copy()
    Kc[0, 2] -= u0
    Kc[1, 2] -= v0
    crop = render(probe, T, Kc, 128, 160)
    assert np.array_equal(crop.depth, full.depth[v0 : v0 + 160, u0 : u0 + 128])


def test_probe_mesh_convention_and_size() -> None:
    probe = make_linear_probe()
    d = bounding_box_dims(probe)
    assert 0.035 < d[0] < 0.07 and 0.012 < d[1] < 0.03 and 0.1 < d[2] < 0.22
    assert probe.vertices[:, 2].max() == pytest.approx(0.0, abs=1e-12)  # face at z = 0, handle towards -z
    assert signed_volume(make_box((1, 2, 3))) == pytest.approx(6.0)
    # The generic face finder recovers the default probe's own frame.
    assert np.allclose(probe_frame_from_mesh(probe), np.eye(4), atol=1e-6)


def test_probe_frame_from_arbitrary_pose() -> None:
    rng = np.random.default_rng(11)
    probe = make_linear_probe()
    T = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 0.1)
    moved = probe.transformed(T)
    est = probe_frame_from_mesh(moved)
    assert np.allclose(est, T, atol=1e-6)


def test_probe_frame_sits_on_the_half_turn_axis_despite_a_notch() -> None:
    # The moments and extents alone tilt z towards the notch (0.7 deg) and move the face centre 1.3 mm; the
    # twin test turns a pose about z, which must map all but the notch onto itself.
    probe = make_convex_probe()
    rng = np.random.default_rng(5)
    T = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 0.1)
    est = probe_frame_from_mesh(probe.transformed(T))
    assert np.degrees(np.arccos(np.clip(est[:3, 2] @ T[:3, 2], -1, 1))) < 0.01
    assert np.linalg.norm(est[:3, 3] - T[:3, 3]) < 2e-5  # the lens apex, on the axis
    assert est[:3, 0] @ T[:3, 0] > 0.999  # x towards the notch


def test_half_turn_axis_refuses_a_shape_without_one() -> None:
    # A triangular prism turned half a turn about its axis meets itself only along lines: no fit is trusted,
    # and the probe frame keeps the axis of its moments.
    prism = make_frustum((0.04, 0.04), (0.04, 0.04), -0.15, 0.0, 3)
    assert half_turn_axis(prism, np.zeros(3), np.array([0.0, 0.0, 1.0])) is None
    # A box is symmetric about its axis: a first guess 3 deg and 2 mm off comes back onto it.
    box = make_box((0.04, 0.02, 0.15), (0.0, 0.0, -0.075))
    c, a = half_turn_axis(box, np.array([0.002, 0.0, 0.0]), np.array([0.05, 0.0, 1.0]))  # type: ignore[misc]
    assert abs(a[2]) > 1 - 1e-9 and np.linalg.norm(c[:2]) < 1e-7


def test_l14_5_probe_frame(plus_dir: Path) -> None:
    mesh = load_stl(plus_dir / "Probe_L14-5_38_lowres.stl")
    T = probe_frame_from_mesh(mesh)
    inP = mesh.transformed(invert(T))
    v = inP.vertices
    assert v[:, 2].max() == pytest.approx(0.0, abs=1e-9)
    assert v[:, 2].min() < -0.12  # 132 mm long, handle towards -z
    assert v[:, 0].max() - v[:, 0].min() > v[:, 1].max() - v[:, 1].min()  # array wider than elevation
    # The STL's long axis is its y, the face at its low-y end (PLUS puts the transducer origin there).
    assert T[1, 2] < -0.99 and T[1, 3] < 0.003


def test_stl_round_trip_binary_and_ascii(tmp_path: Path) -> None:
    probe = make_linear_probe()
    for ascii_ in (False, True):
        p = tmp_path / f"p{int(ascii_)}.stl"
        save_stl(p, probe, ascii=ascii_)
        back = load_stl(p)
        assert len(back.faces) == len(probe.faces)
        assert np.allclose(
            np.sort(back.triangles.reshape(-1, 3), 0),
            np.sort(probe.triangles.reshape(-1, 3), 0),
            atol=1e-9 if ascii_ else 1e-6,
        )


def test_binary_stl_starting_with_solid(tmp_path: Path) -> None:
    p = tmp_path / "b.stl"
    save_stl(p, make_box((0.01, 0.01, 0.01)))
    data = bytearray(p.read_bytes())
    data[:5] = b"solid"
    p.write_bytes(bytes(data))
    assert len(load_stl(p).faces) == 12


def test_bad_stl(tmp_path: Path) -> None:
    p = tmp_path / "bad.stl"
    p.write_bytes(b"\0" * 84 + b"\1\2")
    with pytest.raises(UserError):
        load_stl(p)
    with pytest.raises(UserError):
        load_stl(tmp_path / "missing.stl")
    p.write_bytes(b"\0" * 80 + (5).to_bytes(4, "little") + b"\0" * 50)
    with pytest.raises(UserError, match="declares 5 triangles"):
        load_stl(p)


def test_merge_keeps_colors() -> None:
    a = make_box((1, 1, 1)).with_color((1, 2, 3))
    b = make_box((1, 1, 1))
    m = merge([a, b])
    assert m.face_colors is not None and len(m.faces) == 24
    assert tuple(m.face_colors[0]) == (1, 2, 3) and m.faces.max() == 15


def test_render_speed_small_crop() -> None:
    import time

    probe = make_linear_probe()
    T = make_T(so3_exp(np.array([2.8, 0.2, 0.1])), np.array([0.0, 0.0, 0.5]))
    Kc = K.copy()
    Kc[0, 2] -= 250
    Kc[1, 2] -= 160
    render(probe, T, Kc, 128, 128)
    t0 = time.process_time()
    for _ in range(10):
        render(probe, T, Kc, 128, 128)
    assert (time.process_time() - t0) / 10 < 0.05  # CPU time: a few ms; generous for a shared machine


def test_back_face_culling_same_depth_on_closed_mesh() -> None:
    rng = np.random.default_rng(21)
    probe = make_linear_probe()
    for _ in range(3):
        T = random_pose(rng, 0.5)
        a = render(probe, T, K, 320, 240)
        b = render(probe, T, K, 320, 240, cull_back=True)
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.mask, b.mask)
    # A single triangle seen from behind disappears.
    tri = Mesh(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], float), np.array([[0, 1, 2]]))
    T = make_T(np.eye(3), [0, 0, 0.5])
    assert render(tri, T, K, 640, 480).mask.any()
    front = render(tri, T, K, 640, 480, cull_back=True).mask.any()
    flipped = Mesh(tri.vertices, tri.faces[:, ::-1])
    back = render(flipped, T, K, 640, 480, cull_back=True).mask.any()
    assert front != back


def test_random_triangle_soups_match_ray_casting() -> None:
    from hypothesis import given, settings
    from hypothesis import strategies as st

    # derandomized: CI runs the same 25 cases every time
    @settings(max_examples=25, deadline=None, derandomize=True)
    @given(st.integers(0, 2**32 - 1), st.integers(1, 12))
    def check(seed: int, n: int) -> None:
        rng = np.random.default_rng(seed)
        tri = rng.uniform(-0.1, 0.1, (n, 3, 3)) + np.array([0.0, 0.0, 0.5])
        mesh = Mesh(tri.reshape(-1, 3), np.arange(3 * n).reshape(n, 3))
        Ks = np.array([[150.0, 0, 39.5], [0, 150.0, 29.5], [0, 0, 1]])
        r = render(mesh, np.eye(4), Ks, 80, 60)
        v, u = np.mgrid[0:60, 0:80]
        t, _ = ray_triangle_intersect(np.zeros((4800, 3)), camera_rays(Ks, u.ravel(), v.ravel()), tri)
        d = r.depth.ravel().astype(float)
        hit = np.isfinite(t)
        assert (hit != (d > 0)).sum() <= 3 * n  # only pixel centres exactly on an edge may differ
        both = hit & (d > 0)
        # Where both see something, the depth is the nearest surface's (or an edge-tie neighbour's). A
        # sliver of a triangle may cover no pixel centre at all (seed 309407, n 1): nothing to compare.
        if both.any():
            close = np.abs(t[both] - d[both]) < 1e-6
            assert close.mean() > 0.99

    check()
