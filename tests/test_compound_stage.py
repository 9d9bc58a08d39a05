"""compound.volume and sink.volume stages driven by hand (log-time ordered messages)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlrecon.geometry.transforms import make_T
from mlrecon.io.volume_io import read_volume
from mlrecon.runtime.messages import Calibration, Image, Pose
from mlrecon.runtime.stage import StageConfigError, StageContext, registry


def _stage(type_name: str, tmp_path: Path, **params):
    cls = registry()[type_name]
    full = {k: p.default for k, p in cls.params.items()}
    full.update(params)
    logs: list[str] = []
    ctx = StageContext(
        name="s", rng=np.random.default_rng(0), base_dir=tmp_path, write_roots=(tmp_path,), log=logs.append
    )
    st = cls(full, ctx)
    st.setup()
    return st, logs


def _feed(st, n_frames: int = 12, lag: float = 0.01, drop: int | None = None):
    cal = Calibration(image_to_probe=np.diag([1e-4, 1e-4, 1.0, 1.0]), lag_s=lag)
    outs = list(st.process("calibration", 0, cal))
    ms = 1_000_000
    for i in range(n_frames + 2):
        T = make_T(np.eye(3), np.array([0.0, 0.0, 0.0005 * i]))
        pose = Pose.missing() if i == drop else Pose(T)
        outs += st.process("pose", i * 50 * ms, pose)
        if i < n_frames:
            img = np.full((40, 60), 10 + 10 * i, np.uint8)
            outs += st.process("image", int(i * 50 * ms + lag * 1e9), Image(img, "mono8"))
    outs += list(st.finish())
    return outs


def test_compound_stage_final_volume(tmp_path: Path) -> None:
    st, logs = _stage("compound.volume", tmp_path, hole_filling="none")
    outs = _feed(st)
    assert [o.port for o in outs] == ["coverage", "volume"]
    vol, cov = outs[1].payload, outs[0].payload
    assert vol.data.shape[0] == 12  # 12 frames, 0.5 mm apart along z
    np.testing.assert_array_equal(vol.data[:, 5, 5], 10 + 10 * np.arange(12))
    # the coverage: uint16 hit counts on the same grid, non-zero exactly where a pixel landed
    assert cov.data.dtype == np.uint16 and cov.data.shape == vol.data.shape
    np.testing.assert_array_equal(cov.origin, vol.origin)
    assert cov.data[:, 5, 5].min() >= 1
    assert not logs


def test_compound_stage_skips_frames_without_pose_and_snapshots(tmp_path: Path) -> None:
    st, logs = _stage("compound.volume", tmp_path, bounds_m=[0, 0, 0, 0.006, 0.004, 0.006], snapshot_hz=5.0)
    outs = _feed(st, drop=3)
    snaps, final = outs[:-1], outs[-1]
    assert len(snaps) >= 2
    assert np.count_nonzero(snaps[-1].payload.data) >= np.count_nonzero(snaps[0].payload.data)
    assert "frames skipped" in logs[0]
    assert final.payload.data.max() > 0


def test_sink_writes_inside_allowed_folder_only(tmp_path: Path) -> None:
    st, _ = _stage("compound.volume", tmp_path, hole_filling="none")
    vol = _feed(st)[-1].payload
    sink, logs = _stage("sink.volume", tmp_path, path=str(tmp_path / "v.nrrd"))
    sink.process("volume", 0, vol)
    sink.finish()
    r = read_volume(tmp_path / "v.nrrd")
    np.testing.assert_array_equal(r.data, vol.data)
    assert sink.written_files() == [tmp_path / "v.nrrd"]  # no coverage arrived: none written
    with pytest.raises(StageConfigError, match="outside the allowed"):
        _stage("sink.volume", tmp_path, path="/etc/evil.nrrd")


def test_compound_stage_live_margin_grid(tmp_path: Path) -> None:
    st, _ = _stage("compound.volume", tmp_path, snapshot_hz=10.0, live_margin_m=0.003, hole_filling="none")
    outs = _feed(st)
    assert len(outs) >= 3  # snapshots while compounding, then the final volume
    final = outs[-1].payload
    np.testing.assert_allclose(final.origin, [-0.003, -0.003, -0.003], atol=1e-12)
    assert final.data.shape[0] == 13  # the first frame (z = 0) +- 3 mm; later frames beyond are cut


def test_sink_writes_the_coverage_beside_the_volume(tmp_path: Path) -> None:
    st, _ = _stage("compound.volume", tmp_path, hole_filling="none")
    outs = {o.port: o.payload for o in _feed(st)}
    sink, _ = _stage("sink.volume", tmp_path, path=str(tmp_path / "scan.volume.nrrd"))
    sink.process("coverage", 0, outs["coverage"])
    sink.process("volume", 0, outs["volume"])
    sink.finish()
    cov_path = tmp_path / "scan.volume.coverage.nrrd"
    assert sink.written_files() == [tmp_path / "scan.volume.nrrd", cov_path]
    cov = read_volume(cov_path)
    np.testing.assert_array_equal(cov.data, outs["coverage"].data)
    np.testing.assert_allclose(cov.spacing, outs["volume"].spacing)
