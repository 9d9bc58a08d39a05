"""Grid, masks, hits and compounding of mlrecon.compound (numpy reference), on synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mlrecon.compound import accumulate, hits
from mlrecon.compound.frame_poses import poses_at
from mlrecon.compound.grid import Grid, clip_corners, fixed_point_matrix, grid_from_frames
from mlrecon.compound.masks import clip_mask, fan_mask
from mlrecon.compound.reconstruct import Reconstructor, Settings
from mlrecon.errors import UserError
from mlrecon.geometry.transforms import make_T, so3_exp


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        R = so3_exp(rng.normal(size=3) * 0.3)
        T = make_T(R @ np.diag([0.37, 0.41, 1.0]), np.array([1.0 + i, 2.0, 3.0 + 0.5 * i]))
        out.append(T)
    return np.array(out)


def test_grid_from_frames_plus_rule() -> None:
    T = _poses(3)
    g = grid_from_frames(T, 40, 30, np.array([0.5, 0.5, 0.5]), clip_origin=(2, 3), clip_size=(30, 20))
    c = clip_corners(40, 30, (2, 3), (30, 20))
    np.testing.assert_array_equal(c[:, :2], [[2, 3], [2, 23], [32, 3], [32, 23]])
    pts = np.einsum("nij,kj->nki", T, c)[..., :3].reshape(-1, 3)
    np.testing.assert_allclose(g.origin, pts.min(axis=0))
    span = (pts.max(axis=0) - pts.min(axis=0)) / 0.5
    assert g.dims == tuple(int(math.floor(s + 0.5)) + 1 for s in span)


def test_extent_explosion_and_memory_are_refused() -> None:
    T = _poses(2)
    T[1, :3, 3] = [1e4, 0, 0]
    with pytest.raises(UserError, match="far outside"):
        grid_from_frames(T, 40, 30, np.ones(3) * 0.5, max_extent=1000.0)
    g = Grid(np.zeros(3), np.ones(3), (2000, 2000, 2000))
    with pytest.raises(UserError, match="MiB"):
        Reconstructor(g, (30, 40), Settings(max_bytes=1 << 30))


def test_clip_mask_includes_far_edge_like_plus() -> None:
    m = clip_mask(20, 10, (2, 1), (5, 4))
    cols = np.flatnonzero(m.any(axis=0))
    rows = np.flatnonzero(m.any(axis=1))
    assert cols.tolist() == list(range(2, 8))  # 2 .. 2 + 5 inclusive
    assert rows.tolist() == list(range(1, 6))
    assert clip_mask(20, 10).all()


def test_fan_mask_geometry() -> None:
    m = fan_mask(201, 150, (-30.0, 30.0), (100.0, 0.0), 20.0, 120.0)
    assert m.sum() > 0
    np.testing.assert_array_equal(m, m[:, ::-1])  # symmetric about the apex column
    assert not m[5, 100]  # inside the start radius
    assert m[60, 100]
    assert not m[60, 0]  # outside the 30 degree edge
    v, u = np.nonzero(m)
    r = np.hypot(u - 100.0, v)
    assert r.max() <= 120.0 and r.min() >= 19.0
    ang = np.degrees(np.arctan2(np.abs(u - 100.0), v))
    assert ang.max() <= 30.0 + 1e-9
    assert fan_mask(10, 10, (0.0, 0.0), (5, 0)).all()


def test_nearest_hits_match_float_rounding() -> None:
    rng = np.random.default_rng(1)
    h, w = 30, 40
    frames = rng.integers(0, 255, (1, h, w), dtype=np.uint8)
    g = Grid(np.array([-30.0, -30.0, -30.0]), np.array([0.7, 0.6, 0.9]), (120, 120, 120))
    T = _poses(1)
    M = g.index_from_reference() @ T[0]
    fx = fixed_point_matrix(M[None])
    pix = np.arange(h * w)
    hh = hits.nearest_hits(frames, fx, pix, g.dims)
    u, v = pix % w, pix // w
    p = (M @ np.stack([u, v, 0 * u, 1 + 0 * u]).astype(float))[:3]
    q = np.floor(p + 0.5).astype(int)
    flat = (q[2] * 120 + q[1]) * 120 + q[0]
    np.testing.assert_array_equal(hh.voxel, flat)
    np.testing.assert_array_equal(hh.value, frames[0].ravel())


def test_linear_hits_weights_sum_to_one_and_interpolate_position() -> None:
    rng = np.random.default_rng(2)
    frames = rng.integers(1, 255, (1, 12, 16), dtype=np.uint8)
    g = Grid(np.array([-30.0123, -30.0456, -30.0789]), np.array([0.5, 0.5, 0.5]), (160, 160, 160))
    T = _poses(1, seed=3)
    M = g.index_from_reference() @ T[0]
    pix = np.arange(12 * 16)
    hh = hits.linear_hits(frames, fixed_point_matrix(M[None]), pix, g.dims)
    assert hh.weight is not None
    # group the corners back per pixel: the weighted mean of corner coordinates is the pixel position
    nx = ny = 160
    x, y, z = hh.voxel % nx, (hh.voxel // nx) % ny, hh.voxel // (nx * ny)
    owner = np.repeat(np.arange(pix.size), 8)  # all fractions non-zero here: 8 corners each
    assert hh.voxel.size == 8 * pix.size
    wsum = np.bincount(owner, weights=hh.weight)
    np.testing.assert_allclose(wsum, 1.0, atol=1e-12)
    pos = np.stack([np.bincount(owner, weights=hh.weight * c) for c in (x, y, z)])
    u, v = pix % 16, pix // 16
    p = (M @ np.stack([u, v, 0 * u, 1 + 0 * u]).astype(float))[:3]
    np.testing.assert_allclose(pos, p, atol=1e-8)


def test_compounding_modes_by_hand() -> None:
    vox = np.array([3, 1, 3, 3, 1, 0])
    val = np.array([10, 20, 30, 5, 40, 7], np.uint8)
    h = hits.Hits(vox, val)
    expect = {"latest": [7, 40, 0, 5], "maximum": [7, 40, 0, 30], "mean": [7, 30, 0, 15]}
    for mode, want in expect.items():
        a = accumulate.Accumulator(4, mode)
        a.add(h)
        v, known = a.result()
        assert v.tolist() == want, mode
        assert known.tolist() == [True, True, False, True]


def _plus_mean_loop(n: int, hh: hits.Hits) -> np.ndarray:
    value = np.zeros(n, np.int64)
    acc = np.zeros(n, np.int64)
    for k in range(len(hh)):
        i, x = int(hh.voxel[k]), int(hh.value[k])
        if hh.weight is None:
            if acc[i] <= 65279:
                newa = acc[i] + 256
                value[i] = (x * 256 + value[i] * acc[i]) // newa
                acc[i] = min(newa, 65535)
            else:
                value[i] = int(0.99609375 * x + 0.00390625 * value[i])
        else:  # PLUS's 18.14 fixed point: f, r = acc / 256 raw; fixed division rounds half to even
            f = round(float(hh.weight[k]) * 16384)
            r = int(acc[i]) * 64
            a = f + r
            q = round((f * x + r * int(value[i])) / a * 16384)
            value[i] = (q + 8192) >> 14
            acc[i] = 65535 if a * 256 >= 65535 * 16384 else (a * 256 + 8192) >> 14
    return value


@pytest.mark.parametrize("weighted", [False, True])
def test_plus_mean_rounds_equal_sequential_loop(weighted: bool) -> None:
    rng = np.random.default_rng(4)
    n, k = 50, 4000  # ~80 hits per voxel, some voxels past PLUS's 255-hit overflow when unweighted
    vox = rng.integers(0, n, k)
    vox[:600] = 7  # one voxel with 600+ hits
    hh = hits.Hits(vox, rng.integers(0, 256, k).astype(np.uint8), rng.random(k) if weighted else None)
    value = np.zeros(n, np.uint8)
    acc = np.zeros(n, np.uint16)
    accumulate.plus_mean(value, acc, hh)
    np.testing.assert_array_equal(value, _plus_mean_loop(n, hh))


def test_frame_poses_lag_interpolation_and_skips() -> None:
    T0 = make_T(np.eye(3), np.zeros(3))
    T1 = make_T(so3_exp(np.array([0.0, 0.0, 0.2])), np.array([0.01, 0.0, 0.0]))
    ms = 1_000_000
    times = np.array([0, 50, 100, 400, 600], np.int64) * ms
    Ts = np.stack([T0, T1, T0, T1, T0])
    valid = np.array([True, True, False, True, True])
    lag = 0.02
    frames = np.array([45, 70, 130, 520, 1000], np.int64) * ms  # true times 25, 50, 110, 500, 980 ms
    fp = poses_at(frames, lag, times, Ts, valid, max_gap_s=0.1)
    np.testing.assert_allclose(fp.T[0][:3, 3], [0.005, 0, 0], atol=1e-12)  # halfway: slerp and lerp
    np.testing.assert_allclose(fp.T[0][:3, :3], so3_exp(np.array([0, 0, 0.1])), atol=1e-12)
    np.testing.assert_allclose(fp.T[1], T1, atol=1e-12)  # exactly at a sample
    assert fp.ok.tolist() == [True, True, False, False, False]
    assert fp.missing == 2  # 110 ms brackets the missing sample; 980 ms is after the stream
    assert fp.gap == 1  # 500 ms lies between samples 200 ms apart


def test_reconstructor_refuses_empty_volume() -> None:
    g = Grid(np.zeros(3), np.ones(3), (10, 10, 10))
    r = Reconstructor(g, (8, 8), Settings())
    T = make_T(np.eye(3), np.array([100.0, 100.0, 100.0]))
    r.add_frames(np.full((1, 8, 8), 9, np.uint8), T[None])
    with pytest.raises(UserError, match="empty"):
        r.finish()


def test_frame_poses_skip_the_settling_after_a_reacquisition() -> None:
    ms = 1_000_000
    times = np.arange(0, 1000, 33, dtype=np.int64) * ms  # 30 Hz poses
    valid = np.ones(times.size, bool)
    valid[10:15] = False  # lost 330 .. 462 ms, regained at 495 ms
    Ts = np.tile(np.eye(4), (times.size, 1, 1))
    frames = np.arange(0, 1000, 50, dtype=np.int64) * ms
    plain = poses_at(frames, 0.0, times, Ts, valid, max_gap_s=0.1)
    fp = poses_at(frames, 0.0, times, Ts, valid, max_gap_s=0.1, settle_s=0.1)
    assert plain.settling == 0
    t = frames / ms
    settling = (t >= 495) & (t < 595)  # a stream that starts valid has nothing to settle
    assert fp.ok.tolist() == (plain.ok & ~settling).tolist()
    assert fp.settling == int(np.sum(plain.ok & settling)) == 2  # 500, 550 ms
    late = valid.copy()
    late[:3] = False  # the tracker first finds the probe at 99 ms
    fl = poses_at(frames, 0.0, times, Ts, late, max_gap_s=0.1, settle_s=0.1)
    assert not fl.ok[(t >= 99) & (t < 199)].any() and fl.ok[(t >= 200) & (t < 300)].all()
    assert fp.missing == plain.missing and fp.gap == plain.gap


def test_unimaged_pixels_are_not_pasted() -> None:
    from mlrecon.compound.reconstruct import mark_unimaged

    f = np.full((1, 10, 4), 90, np.uint8)  # rows = depth
    f[0, :, 0] = 0  # a column with no echo at all (lifted off the surface)
    f[0, 6:, 1] = 0  # the beam meets air at row 6
    f[0, 3:5, 2] = 0  # an anechoic vessel with tissue below it
    m = mark_unimaged(f)[0]
    assert not m[:, 0].any() and not m[6:, 1].any() and m[:6, 1].all()
    assert (m[3:5, 2] == 1).all() and (m[:, 3] == 90).all()
    g = Grid(np.zeros(3), np.ones(3), (4, 10, 1))
    T = make_T(np.eye(3), np.zeros(3))[None]  # pixel (u, v) -> voxel (u, v, 0)
    r = Reconstructor(g, (10, 4), Settings(skip_unimaged=True))
    r.add_frames(f, T)
    values, count = r.snapshot()
    assert count.sum() == 10 + 6 + 10  # columns 3, 1 (to the air) and 2
    assert values[0, 3:5, 2].tolist() == [1, 1] and count[0, :, 0].sum() == 0
    plain = Reconstructor(g, (10, 4), Settings())
    plain.add_frames(f, T)
    assert plain.snapshot()[1].sum() == 40
