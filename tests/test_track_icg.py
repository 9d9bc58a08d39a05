"""ICG tracker: Jacobians against finite differences, the contour posterior, the view-model cache, and
tracking a synthetic sweep (accuracy) and a vanished probe (lost, no exception)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlrecon.geometry.transforms import rotation_angle, se3_exp
from mlrecon.render.mesh import make_box, make_linear_probe
from mlrecon.track.icg import ICGConfig, ICGTracker, contour_posterior, depth_system, projection_jacobian
from mlrecon.track.testscene import TestScene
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


@pytest.fixture(scope="module")
def probe_vm(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return cached_view_model(make_linear_probe(), tmp_path_factory.mktemp("cache"), n_views=300)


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
