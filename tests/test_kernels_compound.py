"""OpenCL compounding kernels against the numpy reference: exact for nearest voxel, float rounding for the
trilinear mean."""

from __future__ import annotations

import numpy as np
import pytest

from mlrecon.compound.grid import Grid
from mlrecon.compound.reconstruct import Reconstructor, Settings
from mlrecon.geometry.transforms import make_T, so3_exp

pytest.importorskip("pyopencl")


def _opencl_or_skip() -> None:
    from mlrecon.compound.opencl_backend import device_name
    from mlrecon.errors import UserError

    try:
        device_name()
    except UserError as e:
        pytest.skip(str(e))


def _scene(n: int = 7, h: int = 90, w: int = 120, dtype: type = np.uint8):
    rng = np.random.default_rng(5)
    frames = rng.integers(0, np.iinfo(dtype).max, (n, h, w), endpoint=True).astype(dtype)
    Ts = []
    for i in range(n):
        R = so3_exp(np.array([0.05 * i, 0.25 * i, 0.02]))
        Ts.append(make_T(R @ np.diag([0.31, 0.29, 1.0]), np.array([0.6 * i + 0.123, 1.7, 2.9 + 0.3 * i])))
    g = Grid(np.array([-40.0, -5.0, -40.0]), np.array([0.9, 0.8, 0.7]), (100, 40, 120))
    return frames, np.array(Ts), g


def _both(settings: Settings, frames: np.ndarray, Ts: np.ndarray, g: Grid):
    out = {}
    for be in ("numpy", "opencl"):
        r = Reconstructor(g, frames.shape[1:], settings, dtype=frames.dtype, backend=be)
        r.add_frames(frames[:3], Ts[:3])  # two batches: state carries over
        r.add_frames(frames[3:], Ts[3:])
        out[be] = r.snapshot()
    return out["numpy"], out["opencl"]


@pytest.mark.parametrize("mode", ["mean", "maximum", "latest"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_nearest_voxel_is_exact(mode: str, dtype: type) -> None:
    _opencl_or_skip()
    frames, Ts, g = _scene(dtype=dtype)
    s = Settings(interpolation="nearest", compounding=mode, clip_origin=(5, 4), clip_size=(100, 70))
    (v0, c0), (v1, c1) = _both(s, frames, Ts, g)
    assert np.count_nonzero(c0) > 1000
    np.testing.assert_array_equal(c0, c1)
    np.testing.assert_array_equal(v0, v1)


@pytest.mark.parametrize("mode", ["maximum", "latest"])
def test_trilinear_max_latest_exact(mode: str) -> None:
    _opencl_or_skip()
    frames, Ts, g = _scene()
    (v0, c0), (v1, c1) = _both(Settings(interpolation="linear", compounding=mode), frames, Ts, g)
    np.testing.assert_array_equal(c0, c1)
    np.testing.assert_array_equal(v0, v1)


@pytest.mark.parametrize("mode", ["maximum", "latest"])
def test_plus_fixed_point_trilinear_exact(mode: str) -> None:
    _opencl_or_skip()
    frames, Ts, g = _scene()
    s = Settings(interpolation="linear", compounding=mode, plus_arithmetic=True)
    (v0, c0), (v1, c1) = _both(s, frames, Ts, g)
    np.testing.assert_array_equal(c0, c1)
    np.testing.assert_array_equal(v0, v1)


def test_trilinear_mean_within_float_rounding() -> None:
    _opencl_or_skip()
    frames, Ts, g = _scene()
    s = Settings(interpolation="linear", compounding="mean", pixel_rejection_threshold=20)
    (v0, c0), (v1, c1) = _both(s, frames, Ts, g)
    np.testing.assert_array_equal(c0, c1)
    d = np.abs(v0.astype(int) - v1.astype(int))
    assert d.max() <= 1
    assert np.count_nonzero(d) <= 1e-3 * np.count_nonzero(c0)


def test_latest_key_rebase_keeps_results() -> None:
    _opencl_or_skip()
    from mlrecon.compound import opencl_backend

    frames, Ts, g = _scene(n=5)
    s = Settings(interpolation="nearest", compounding="latest")
    r = Reconstructor(g, frames.shape[1:], s, backend="opencl")
    r._cl.key_base = 2**32 - 1 - 3 * r._cl.n_pix  # force a rebase on the second batch
    r.add_frames(frames[:2], Ts[:2])
    r.add_frames(frames[2:], Ts[2:])
    ref = Reconstructor(g, frames.shape[1:], s, backend="numpy")
    ref.add_frames(frames, Ts)
    np.testing.assert_array_equal(r.snapshot()[0], ref.snapshot()[0])
    assert opencl_backend.CHUNK > 1


@pytest.mark.parametrize(
    "R,scale,reject",
    [
        (np.eye(3), (0.25, 0.25), None),  # axis aligned: two steps are 0, boundaries fall on exact halves
        (np.diag([-1.0, -1.0, 1.0]), (0.25, 0.25), None),  # negative exact steps from exact boundaries
        (so3_exp(np.array([0.0, 0.0, np.pi])), (1.7, 1.3), 30),  # reversed axes, pixels larger than voxels
        (so3_exp(np.array([0.4, -1.1, 2.5])), (0.11, 0.13), 200),  # oblique, long runs, most pixels rejected
    ],
)
def test_nearest_runs_exact_for_any_step(
    R: np.ndarray, scale: tuple[float, float], reject: float | None
) -> None:
    """The run-walking kernels compute where the voxel changes along a row: exact for zero, negative,
    small and large steps and for frames partly outside the grid."""
    _opencl_or_skip()
    rng = np.random.default_rng(8)
    frames = rng.integers(0, 256, (5, 70, 150)).astype(np.uint8)
    Ts = np.array(
        [
            make_T(R @ np.diag([scale[0], scale[1], 1.0]), np.array([-3.0 + i, 2.0, 1.0 + 0.5 * i]))
            for i in range(5)
        ]
    )
    g = Grid(np.array([-20.0, -20.0, -20.0]), np.array([0.5, 0.5, 0.5]), (60, 70, 80))
    for mode in ("mean", "maximum"):
        s = Settings(interpolation="nearest", compounding=mode, pixel_rejection_threshold=reject)
        (v0, c0), (v1, c1) = _both(s, frames, Ts, g)
        assert np.count_nonzero(c0) > 500
        np.testing.assert_array_equal(c0, c1)
        np.testing.assert_array_equal(v0, v1)
