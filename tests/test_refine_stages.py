"""The refine.* stages: same ports, one output per input at its log time, missing stays missing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlrecon.geometry.transforms import make_T, rotation_angle, so3_exp
from mlrecon.refine.dataset import make_scan
from mlrecon.refine.inference import DEFAULT_MODEL, OnlineRefiner, OnnxRefiner, refine_sequence
from mlrecon.runtime.messages import Pose
from mlrecon.runtime.stage import Out, StageConfigError, StageContext, registry

NAMES = [
    "refine.none",
    "refine.kalman",
    "refine.mean",
    "refine.median",
    "refine.one_euro",
    "refine.pose_refiner",
]
needs_model = pytest.mark.skipif(
    not DEFAULT_MODEL.is_file(), reason=f"shipped model {DEFAULT_MODEL} is absent"
)


def _make(name: str, **params: object):  # type: ignore[no-untyped-def]
    cls = registry()[name]
    full = {k: p.default for k, p in cls.params.items()}
    full.update(params)
    stage = cls(full, StageContext(name="r", rng=np.random.default_rng(0)))
    stage.setup()
    return stage


def _run(stage, poses: list[tuple[int, Pose]]) -> list[Out]:  # type: ignore[no-untyped-def]
    out: list[Out] = []
    for ts, p in poses:
        out += list(stage.process("pose", ts, p))
    out += list(stage.finish())
    return out


def _stream(T: np.ndarray, valid: np.ndarray) -> list[tuple[int, Pose]]:
    return [(int(i * 33_333_333), Pose(T[i], "camera", bool(valid[i]))) for i in range(len(T))]


def test_all_stages_registered_with_the_same_ports() -> None:
    reg = registry()
    for name in NAMES:
        cls = reg[name]
        assert set(cls.inputs) == {"pose"} and set(cls.outputs) == {"pose"}
        assert cls.inputs["pose"].type is Pose and cls.outputs["pose"].type is Pose
        assert cls.__doc__


@pytest.mark.parametrize("name", NAMES)
def test_constant_pose_unchanged_and_missing_stays_missing(name: str) -> None:
    if name == "refine.pose_refiner" and not DEFAULT_MODEL.is_file():
        pytest.skip("shipped model absent")
    T0 = make_T(so3_exp(np.array([2.0, -0.4, 0.3])), np.array([0.02, 0.01, 0.5]))
    n = 90
    T = np.tile(T0, (n, 1, 1))
    valid = np.ones(n, bool)
    valid[[0, 30, 31, 32, 89]] = False
    out = _run(_make(name), _stream(T, valid))
    assert [o.log_time_ns for o in out] == [ts for ts, _ in _stream(T, valid)]
    assert all(o.port == "pose" for o in out)
    assert [o.payload.valid for o in out] == list(valid)
    tol = 1e-6 if name == "refine.pose_refiner" else 1e-12  # the network runs in float32
    for o in out:
        if o.payload.valid:
            np.testing.assert_allclose(o.payload.T, T0, atol=tol)
        assert o.payload.frame_id == "camera"


@pytest.mark.parametrize("name", ["refine.mean", "refine.median"])
def test_window_stage_matches_the_array_function_and_emits_with_latency(name: str) -> None:
    from mlrecon.refine.baselines import mean_filter, median_filter

    scan = make_scan(np.random.default_rng(3), mode="free", seconds=4.0)
    stage = _make(name, window=9)
    stream = _stream(scan.noisy, scan.valid)
    emitted = [len(list(stage.process("pose", ts, p))) for ts, p in stream]
    assert sum(emitted[:4]) == 0 and all(e == 1 for e in emitted[4:])  # latency window // 2 = 4 frames
    tail = list(stage.finish())
    assert len(tail) == 4
    fn = mean_filter if name == "refine.mean" else median_filter
    ref = fn(scan.noisy, scan.valid, 9)
    out = _run(_make(name, window=9), stream)
    for i, o in enumerate(out):
        if o.payload.valid:
            np.testing.assert_allclose(o.payload.T, ref[i], atol=1e-12)


def test_even_window_is_a_config_error() -> None:
    with pytest.raises(StageConfigError, match="odd"):
        _make("refine.median", window=10)


def test_pose_refiner_bad_model_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(StageConfigError, match="does not exist"):
        _make("refine.pose_refiner", model=str(tmp_path / "missing.onnx"))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(StageConfigError, match="cannot load"):
        _make("refine.pose_refiner", model=str(bad))
    if DEFAULT_MODEL.is_file():
        with pytest.raises(StageConfigError, match="latency"):
            _make("refine.pose_refiner", mode="online", window=16, latency=16)


def _errors(T: np.ndarray, clean: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    e = np.linalg.norm(T[:, :3, 3] - clean[:, :3, 3], axis=1)[valid]
    return float(e.mean()), float(e.max())


@needs_model
def test_shipped_refiner_reduces_error_on_a_held_out_scan() -> None:
    scan = make_scan(np.random.default_rng(2024), mode="free", seconds=30.0)
    refiner = OnnxRefiner()
    out = refine_sequence(refiner, scan.t, scan.noisy, scan.valid)
    ape0, md0 = _errors(scan.noisy, scan.clean, scan.valid)
    ape1, md1 = _errors(out, scan.clean, scan.valid)
    assert ape1 < ape0 and md1 < md0
    s1 = refine_sequence(refiner, scan.t, scan.noisy, scan.valid, output="stage1")
    assert not np.allclose(s1, out)


@needs_model
def test_pose_refiner_stage_offline_and_online_modes() -> None:
    scan = make_scan(np.random.default_rng(77), mode="free", seconds=12.0)
    stream = _stream(scan.noisy, scan.valid)
    offline = _make("refine.pose_refiner")
    assert all(not list(offline.process("pose", ts, p)) for ts, p in stream)  # nothing until the end
    out_off = list(offline.finish())
    assert [o.log_time_ns for o in out_off] == [ts for ts, _ in stream]
    online = _make("refine.pose_refiner", mode="online", window=128, latency=10)
    counts = [len(list(online.process("pose", ts, p))) for ts, p in stream]
    assert sum(counts[:10]) == 0 and all(c == 1 for c in counts[10:])  # latency of 10 frames
    tail = list(online.finish())
    assert len(tail) == 10
    valid = scan.valid
    T_off = np.stack([o.payload.T for o in out_off])
    assert [o.payload.valid for o in out_off] == list(valid)
    assert _errors(T_off, scan.clean, valid)[0] < _errors(scan.noisy, scan.clean, valid)[0]


@needs_model
def test_online_refiner_restarts_after_a_long_gap() -> None:
    scan = make_scan(np.random.default_rng(5), mode="linear", seconds=6.0)
    refiner = OnnxRefiner()
    online = OnlineRefiner(refiner, window=64, latency=5, max_gap=10)
    keys: list[object] = []
    poses: list[np.ndarray | None] = []
    for i in range(len(scan.t)):
        missing = 50 <= i < 80
        for k, T in online.push(i, float(scan.t[i]), None if missing else scan.noisy[i]):
            keys.append(k)
            poses.append(T)
    for k, T in online.flush():
        keys.append(k)
        poses.append(T)
    assert keys == list(range(len(scan.t)))  # every frame exactly once, in order
    assert all((T is None) == (50 <= k < 80) for k, T in zip(keys, poses, strict=True))  # type: ignore[operator]


@needs_model
def test_refiner_splits_at_long_gaps() -> None:
    scan = make_scan(np.random.default_rng(6), mode="linear", seconds=8.0)
    valid = scan.valid.copy()
    valid[100:160] = False
    refiner = OnnxRefiner()
    full = refine_sequence(refiner, scan.t, scan.noisy, valid, max_gap=30)
    first = refine_sequence(refiner, scan.t[:100], scan.noisy[:100], valid[:100], max_gap=30)
    np.testing.assert_allclose(full[:100][valid[:100]], first[valid[:100]], atol=1e-9)
    r = rotation_angle(np.swapaxes(full[valid, :3, :3], 1, 2) @ scan.clean[valid, :3, :3])
    assert np.rad2deg(r).max() < 5


@needs_model
def test_end_padding_keeps_constant_poses_and_changes_only_the_edges() -> None:
    refiner = OnnxRefiner()
    T0 = make_T(so3_exp(np.array([0.1, -0.2, 0.3])), np.array([0.01, 0.02, 0.45]))
    const = np.repeat(T0[None], 80, axis=0)
    np.testing.assert_allclose(refiner.refine_dense(const, pad=32), const, atol=1e-6)
    scan = make_scan(np.random.default_rng(5), mode="free", seconds=40.0)
    dense = scan.noisy[:1000]
    plain, padded = refiner.refine_dense(dense), refiner.refine_dense(dense, pad=32)
    assert padded.shape == plain.shape
    # the receptive field is +-288 frames: the middle of a 1000-frame sequence does not see the ends
    np.testing.assert_allclose(padded[300:700], plain[300:700], atol=1e-6)
    assert not np.allclose(padded[-5:], plain[-5:], atol=1e-6)
    np.testing.assert_allclose(refiner.refine_dense(dense[:3], pad=32).shape, (3, 4, 4))
