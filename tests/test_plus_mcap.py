"""import-plus / export-plus: PLUS sequences <-> MCAP, exact round trips, channels in metres, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file

from mlrecon.cli import main
from mlrecon.errors import UserError
from mlrecon.io.mcap_io import Recorder, read
from mlrecon.io.plus_mcap import mcap_to_sequence, pose_channel, sequence_to_mcap
from mlrecon.io.plus_sequence import PlusSequence, format_matrix, read_sequence, write_sequence
from mlrecon.runtime.messages import Image, Pose, Text


def _assert_same(a: PlusSequence, b: PlusSequence) -> None:
    assert b.images.dtype == a.images.dtype and b.images.shape == a.images.shape
    assert b.images.tobytes() == a.images.tobytes()
    assert b.frame_fields == a.frame_fields
    for name in a.transform_names():
        ma, oka = a.transform(name)
        mb, okb = b.transform(name)
        assert np.abs(ma - mb).max() <= 1e-9 and np.array_equal(oka, okb)
    for k in ("ElementSpacing", "UltrasoundImageOrientation", "Offset", "TransformMatrix"):
        assert a.header.get(k) == b.header.get(k)


def test_spine_round_trip_via_cli(plus_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = plus_file("SpinePhantomFreehand.igs.mha")
    assert main(["import-plus", str(src), "--out", str(tmp_path / "r.mcap"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 21 and info["channels"]["/tracker/probe_to_tracker"] == 21
    for suffix in (".igs.mha", ".igs.nrrd"):
        assert main(["export-plus", str(tmp_path / "r.mcap"), "--out", str(tmp_path / f"back{suffix}")]) == 0
        _assert_same(read_sequence(src), read_sequence(tmp_path / f"back{suffix}"))


def test_channels_are_metres_and_invalid_is_missing(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (3, 4, 5), dtype=np.uint8)
    m = np.eye(4)
    m[:3, 3] = [100.0, -20.0, 5.0]  # mm
    fields = [
        {
            "ProbeToReferenceTransform": format_matrix(m),
            "ProbeToReferenceTransformStatus": "INVALID" if i == 1 else "OK",
            "Timestamp": f"{2.0 + i * 0.05:.6f}",
            "ImageStatus": "OK",
            "Note": f"custom {i}",
        }
        for i in range(3)
    ]
    seq = PlusSequence(imgs, fields, {"UltrasoundImageOrientation": "MF", "ElementSpacing": "0.2 0.2 1"})
    sequence_to_mcap(seq, tmp_path / "r.mcap")
    got = {topic: [] for topic in ("/us/image", "/tracker/probe_to_reference", "/plus/frame_fields")}
    for topic, t, payload in read(tmp_path / "r.mcap"):
        got[topic].append((t, payload))
    poses = got["/tracker/probe_to_reference"]
    assert [p.valid for _, p in poses] == [True, False, True]
    np.testing.assert_allclose(poses[0][1].T[:3, 3], [0.1, -0.02, 0.005])
    assert [t for t, _ in poses] == [2_000_000_000, 2_050_000_000, 2_100_000_000]
    assert isinstance(got["/us/image"][2][1], Image) and np.array_equal(got["/us/image"][2][1].data, imgs[2])
    back = mcap_to_sequence(tmp_path / "r.mcap")
    _assert_same(seq, back)
    assert back.frame_fields[1]["Note"] == "custom 1"


@pytest.mark.parametrize(("dtype", "ncomp"), [("u2", 1), ("f4", 1), ("u1", 3)])
def test_other_pixel_types_round_trip(tmp_path: Path, dtype: str, ncomp: int) -> None:
    shape = (2, 3, 4) + ((ncomp,) if ncomp > 1 else ())
    imgs = (np.random.default_rng(1).random(shape) * 1000).astype(dtype)
    header = {"ElementNumberOfChannels": str(ncomp)} if ncomp > 1 else {}
    seq = PlusSequence(imgs, [{"Timestamp": "1.0"}, {"Timestamp": "1.5"}], header)
    sequence_to_mcap(seq, tmp_path / "r.mcap")
    back = mcap_to_sequence(tmp_path / "r.mcap")
    assert back.images.tobytes() == imgs.tobytes() and back.images.dtype == imgs.dtype
    out = write_sequence(back, tmp_path / "x.seq.mha")
    assert read_sequence(out).images.tobytes() == imgs.tobytes()


def test_tracker_only_sequence_round_trip(tmp_path: Path) -> None:
    fields = [{"ProbeToTrackerTransform": format_matrix(np.eye(4)), "Timestamp": f"{i}.25"} for i in range(5)]
    seq = PlusSequence(np.zeros((5, 0, 0), np.uint8), fields, {"DimSize": "0 0 5"})
    info = sequence_to_mcap(seq, tmp_path / "t.mcap")
    assert "/us/image" not in info["channels"]  # type: ignore[operator]
    back = mcap_to_sequence(tmp_path / "t.mcap")
    assert back.images.shape == (5, 0, 0) and back.frame_fields == fields


def test_export_of_a_non_plus_recording(tmp_path: Path) -> None:
    """A recording written by the pipeline (no frame fields): image + /tracker pose channels -> mm."""
    with Recorder(tmp_path / "sim.mcap") as rec:
        for i in range(3):
            t = 1_000_000_000 + i * 50_000_000
            T = np.eye(4)
            T[:3, 3] = [0.01 * i, 0.02, 0.3]
            rec.write("/tracker/probe_to_reference", t, Pose(T, "reference"))
            rec.write("/us/image", t, Image(np.full((4, 6), i, np.uint8)))
    seq = mcap_to_sequence(tmp_path / "sim.mcap")
    m, ok = seq.transform("ProbeToReference")
    assert ok.all() and np.allclose(m[2, :3, 3], [20.0, 20.0, 300.0])
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.05, 1.1])
    with pytest.raises(UserError, match="has no Pose messages"):
        mcap_to_sequence(tmp_path / "sim.mcap", pose_channels={"ProbeToCamera": "/probe/pose/tracked"})


def test_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["import-plus", str(tmp_path / "none.mha"), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "no such sequence file" in capsys.readouterr().err
    (tmp_path / "bad.mha").write_bytes(b"NDims = 3\nDimSize = 2 2\nElementDataFile = LOCAL\n")
    assert main(["import-plus", str(tmp_path / "bad.mha"), "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.mha" in err and "\n" not in err
    with Recorder(tmp_path / "empty.mcap") as rec:
        rec.write("/other", 1, Text("hello"))
    assert main(["export-plus", str(tmp_path / "empty.mcap"), "--out", str(tmp_path / "o.mha")]) == 2
    assert "no Image messages on /us/image" in capsys.readouterr().err
    assert (
        main(["export-plus", str(tmp_path / "empty.mcap"), "--out", str(tmp_path / "o.mha"), "--pose", "bad"])
        == 2
    )


def test_pose_channel_names() -> None:
    assert pose_channel("ProbeToTracker") == "/tracker/probe_to_tracker"
    assert pose_channel("StylusTipToReference") == "/tracker/stylus_tip_to_reference"


def test_import_with_plus_config_writes_the_calibration(plus_dir: Path, tmp_path: Path) -> None:
    src = plus_file("SpinePhantomFreehand.igs.mha")
    cfg = plus_file("PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml")
    assert main(["import-plus", str(src), "--out", str(tmp_path / "r.mcap"), "--plus-config", str(cfg)]) == 0
    ((t, c),) = [(t, p) for _, t, p in read(tmp_path / "r.mcap", ["/calibration/image_to_probe"])]
    assert t == 215_102_186_000
    np.testing.assert_allclose(c.image_to_probe[0], [-1.57821e-06, 7.85919e-05, -8.03285e-06, 0.0153978])
    assert main(["export-plus", str(tmp_path / "r.mcap"), "--out", str(tmp_path / "b.igs.mha")]) == 0
    _assert_same(read_sequence(src), read_sequence(tmp_path / "b.igs.mha"))
