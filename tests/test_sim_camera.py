"""Depth and colour noise statistics against the documented structured-light model."""

from __future__ import annotations

import numpy as np
import pytest

from mlrecon.sim.camera import ColorNoiseModel, DepthNoiseModel, astra2_intrinsics

W, H = 320, 240
K = astra2_intrinsics(W, H)


def plane(z: float) -> tuple[np.ndarray, np.ndarray]:
    depth = np.full((H, W), z)
    normals = np.zeros((H, W, 3), np.float32)
    normals[..., 2] = -1.0
    return depth, normals


@pytest.mark.parametrize("z", [0.5, 0.8, 1.5, 3.0])
def test_depth_std_follows_model(z: float) -> None:
    model = DepthNoiseModel()
    rng = np.random.default_rng(1)
    depth, normals = plane(z)
    out = model.apply(depth, normals, K, rng).astype(float)
    valid = out > 0
    # Centre region: nearly head-on rays (off-axis angle adds the small theta term).
    c = np.zeros_like(valid)
    c[H // 4 : 3 * H // 4, W // 4 : 3 * W // 4] = True
    sel = valid & c
    measured = out[sel].std()
    expected = np.sqrt(float(model.sigma(z, 0.0)) ** 2 + model.quantum**2 / 12)
    assert measured == pytest.approx(expected, rel=0.06)
    assert abs(out[sel].mean() - z) < 0.002 + 3 * expected / np.sqrt(sel.sum())
    # Quantised to 1 mm.
    assert np.allclose(np.round(out[valid] / 1e-3) * 1e-3, out[valid], atol=1e-6)
    # Few holes on a head-on plane (the random 0.3 % dropout).
    assert 0.001 < 1 - valid.mean() < 0.01


def test_std_grows_with_square_of_distance() -> None:
    m = DepthNoiseModel()
    z = np.array([0.5, 1.0, 2.0, 4.0])
    s = m.sigma(z)
    assert np.all(np.diff(s) > 0)
    assert s[3] / s[2] == pytest.approx((m.a + m.b * 3.6**2) / (m.a + m.b * 1.6**2))
    assert float(m.sigma(0.6)) == pytest.approx(1.276e-3, rel=1e-3)


def test_grazing_angle_holes() -> None:
    model = DepthNoiseModel()
    rng = np.random.default_rng(2)
    depth, normals = plane(0.7)
    for deg, lo, hi in ((0, 0.0, 0.01), (80, 0.55, 0.8), (87, 0.99, 1.0)):
        n = np.zeros((H, W, 3), np.float32)
        th = np.deg2rad(deg)
        # Tilt the normal away from the ray of each pixel by `deg` (about the x axis of that ray's frame).
        from mlrecon.sim.camera import unit_rays

        ray = unit_rays(H, W, float(K[0, 0]), float(K[0, 2]), float(K[1, 2]), float(K[1, 1]))
        perp = np.cross(ray, np.array([1.0, 0, 0]))
        perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
        n = (-np.cos(th) * ray + np.sin(th) * perp).astype(np.float32)
        out = model.apply(depth, n, K, rng)
        holes = (out == 0).mean()
        assert lo <= holes <= hi, (deg, holes)


def test_projector_shadow_right_of_near_object() -> None:
    model = DepthNoiseModel(dropout=0.0, edge_flicker=0.0)
    rng = np.random.default_rng(3)
    depth, normals = plane(0.8)
    depth[80:160, 100:160] = 0.5  # a box 0.3 m nearer
    out = model.apply(depth, normals, K, rng)
    f = K[0, 0]
    width = f * model.baseline * (1 / 0.5 - 1 / 0.8)
    row = out[120]
    right = row[160 : 160 + int(width) - 1]
    assert np.all(right == 0)  # the shadow band on the projector side
    assert row[160 + int(width) + 2] > 0
    assert np.all(row[90:100] > 0)  # no shadow on the other side
    assert np.all(out[120, 105:155] > 0)  # the box itself is measured


def test_depth_deterministic_per_rng() -> None:
    model = DepthNoiseModel()
    depth, normals = plane(0.6)
    a = model.apply(depth, normals, K, np.random.default_rng(5))
    b = model.apply(depth, normals, K, np.random.default_rng(5))
    c = model.apply(depth, normals, K, np.random.default_rng(6))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_color_noise_level() -> None:
    model = ColorNoiseModel()
    img = np.full((H, W, 3), 128, np.uint8)
    out = model.apply(img, 1.0, np.random.default_rng(0)).astype(float)
    expected = np.sqrt(model.read_dn**2 + model.shot**2 * 128 + 1 / 12)
    assert out.std() == pytest.approx(expected, rel=0.05)
    assert out.mean() == pytest.approx(128, abs=0.1)
    bright = model.apply(img, 1.05, np.random.default_rng(0)).astype(float)
    assert bright.mean() == pytest.approx(128 * 1.05, abs=0.2)
