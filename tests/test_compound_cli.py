"""mlrecon compound / eval volume command lines on a small recording written here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mlrecon.cli import main
from mlrecon.geometry.transforms import make_T
from mlrecon.io.mcap_io import Recorder
from mlrecon.io.volume_io import coverage_path, read_volume
from mlrecon.runtime.messages import Calibration, Image, Pose


def _recording(path: Path, *, with_poses: bool = True, far: bool = False) -> Path:
    ms = 1_000_000
    with Recorder(path) as rec:
        rec.write(
            "/calibration/image_to_probe",
            0,
            Calibration(image_to_probe=np.diag([2e-4, 2e-4, 1.0, 1.0]), lag_s=0.0),
        )
        for i in range(10):
            t = (i + 1) * 50 * ms
            if with_poses:
                T = make_T(np.eye(3), np.array([0.0, 0.0, 0.001 * i + (5.0 if far and i == 9 else 0.0)]))
                rec.write("/truth/probe_pose", t, Pose(T))
            img = np.full((30, 40), 20 + 20 * i, np.uint8)
            rec.write("/us/image", t, Image(img, "mono8"))
    return path


def test_compound_recording_writes_volume_and_coverage(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rec = _recording(tmp_path / "r.mcap")
    out = tmp_path / "v.nrrd"
    rc = main(
        ["compound", "--input", str(rec), "--out", str(out), "--backend", "numpy", "--fill", "none", "--json"]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames_used"] == 10 and res["pose_channel"] == "/truth/probe_pose"
    v = read_volume(out)
    assert v.data.shape[0] == 19  # 9 mm sweep at 0.5 mm
    np.testing.assert_array_equal(v.data[::2, 5, 5], 20 + 20 * np.arange(10))
    cov = read_volume(coverage_path(out)).data
    assert cov[::2].min() > 0 and cov[1::2].max() == 0  # every other slice is a hole without filling
    rc = main(["compound", "--input", str(rec), "--out", str(tmp_path / "f.mha"), "--backend", "numpy"])
    assert rc == 0
    filled = read_volume(tmp_path / "f.mha").data
    assert filled[1::2, 5, 5].min() > 0  # the gradient-aware fill closed the gaps


@pytest.mark.parametrize(
    "kwargs,args,message",
    [
        ({"with_poses": False}, [], "no pose messages"),
        ({"far": True}, [], "far outside"),
        ({}, ["--max-memory-mb", "0.001"], "MiB"),
    ],
)
def test_compound_bad_input_is_one_sentence(
    tmp_path: Path, capsys: pytest.CaptureFixture, kwargs: dict, args: list, message: str
) -> None:
    rec = _recording(tmp_path / "r.mcap", **kwargs)
    rc = main(
        ["compound", "--input", str(rec), "--out", str(tmp_path / "v.nrrd"), "--backend", "numpy", *args]
    )
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "v.nrrd").exists()


def test_compound_refuses_bad_suffix_and_missing_config(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    rec = _recording(tmp_path / "r.mcap")
    assert main(["compound", "--input", str(rec), "--out", str(tmp_path / "v.vtk")]) == 2
    seq = tmp_path / "s.igs.mha"
    seq.write_bytes(b"x")
    assert main(["compound", "--input", str(seq), "--out", str(tmp_path / "v.mha")]) == 2
    assert "--plus-config" in capsys.readouterr().err
