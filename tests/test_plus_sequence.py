"""PLUS sequence files: reading the shared PLUS data, writing, round trips and bad headers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file

from mlrecon.errors import UserError
from mlrecon.io.plus_sequence import PlusSequence, parse_sequence_bytes, read_sequence, write_sequence


def test_read_spine_phantom(plus_dir: Path) -> None:
    seq = read_sequence(plus_file("SpinePhantomFreehand.igs.mha"))
    assert seq.images.shape == (21, 616, 820)
    assert seq.images.dtype == np.uint8
    assert seq.dimensions == (820, 616)
    assert seq.orientation == "MFA"
    np.testing.assert_array_equal(seq.spacing, [1, 1, 1])
    assert seq.header["ElementSpacing"] == "1 1 1"
    assert set(seq.transform_names()) == {"ProbeToTracker", "ReferenceToTracker", "StylusToTracker"}
    mats, ok = seq.transform("ProbeToTracker")
    assert mats.shape == (21, 4, 4) and ok.all()
    np.testing.assert_allclose(mats[0, 0], [0.231245, 0.951424, -0.203269, 172.641])
    np.testing.assert_allclose(mats[0, 3], [0, 0, 0, 1])
    ts = seq.timestamps
    assert ts[0] == pytest.approx(215.102186) and np.all(np.diff(ts) > 0)
    assert seq.image_status.all()
    # Real B-mode content, not zeros.
    assert seq.images.mean() > 5


def test_tracker_only_sequence(plus_dir: Path) -> None:
    seq = read_sequence(plus_file("WaterTankBottomTranslationTrackerBuffer.igs.mha"))
    assert len(seq) == 5000 and seq.images.shape[1:] == (0, 0)
    assert not seq.image_status.any()  # every ImageStatus is INVALID in a tracker buffer
    mats, ok = seq.transform("ProbeToTrackerTransform")
    assert ok.sum() > 4000
    assert "UnfilteredTimestamp" in seq.field_names() and "FrameNumber" in seq.field_names()


def test_missing_transform_is_one_sentence(plus_dir: Path) -> None:
    seq = read_sequence(plus_file("SpinePhantomFreehand.igs.mha"))
    with pytest.raises(UserError, match="no per-frame field NeedleToTrackerTransform"):
        seq.transform("NeedleToTracker")


def _synthetic(dtype: str = "u1", ncomp: int = 1) -> PlusSequence:
    rng = np.random.default_rng(3)
    shape = (4, 5, 7) + ((ncomp,) if ncomp > 1 else ())
    imgs = (rng.random(shape) * 200).astype(dtype)
    fields = []
    for i in range(4):
        m = np.eye(4)
        m[:3, 3] = [i * 1.25, -3.0, 1e-7 * i]
        fields.append(
            {
                "ProbeToTrackerTransform": " ".join(repr(float(x)) for x in m.ravel()),
                "ProbeToTrackerTransformStatus": "INVALID" if i == 2 else "OK",
                "Timestamp": f"{10 + 0.05 * i:.6f}",
                "ImageStatus": "OK",
                "MyCustomField": f"value {i}",
            }
        )
    header = {
        "ElementSpacing": "0.1 0.2 1",
        "UltrasoundImageOrientation": "MF",
        "Kinds": "domain domain list",
    }
    if ncomp > 1:
        header["ElementNumberOfChannels"] = str(ncomp)
    return PlusSequence(imgs, fields, header)


@pytest.mark.parametrize("suffix", [".igs.mha", ".seq.mha", ".igs.nrrd"])
@pytest.mark.parametrize("compress", [True, False])
@pytest.mark.parametrize(("dtype", "ncomp"), [("u1", 1), ("u2", 1), ("f4", 1), ("u1", 3)])
def test_write_read_round_trip(tmp_path: Path, suffix: str, compress: bool, dtype: str, ncomp: int) -> None:
    seq = _synthetic(dtype, ncomp)
    out = write_sequence(seq, tmp_path / f"x{suffix}", compress=compress)
    back = read_sequence(out)
    assert back.images.dtype == seq.images.dtype
    np.testing.assert_array_equal(back.images, seq.images)
    assert back.frame_fields == seq.frame_fields
    assert back.header["ElementSpacing"] == "0.1 0.2 1"
    assert back.orientation == "MF"
    m, ok = back.transform("ProbeToTracker")
    assert ok.tolist() == [True, True, False, True]
    assert m[3, 0, 3] == 3.75


def test_real_file_round_trip_exact(plus_dir: Path, tmp_path: Path) -> None:
    seq = read_sequence(plus_file("SpinePhantomFreehand.igs.mha"))
    for suffix in (".igs.mha", ".igs.nrrd"):
        back = read_sequence(write_sequence(seq, tmp_path / f"spine{suffix}"))
        assert back.images.tobytes() == seq.images.tobytes()
        assert back.frame_fields == seq.frame_fields
        assert back.orientation == "MFA"


def test_separate_data_file(tmp_path: Path) -> None:
    imgs = np.arange(2 * 3 * 4, dtype=">u2").reshape(2, 3, 4)
    (tmp_path / "d.raw").write_bytes(imgs.tobytes())
    (tmp_path / "h.mhd").write_text(
        "ObjectType = Image\nNDims = 3\nBinaryDataByteOrderMSB = True\nDimSize = 4 3 2\n"
        "ElementType = MET_USHORT\nSeq_Frame0001_Timestamp = 2.5\nElementDataFile = d.raw\n"
    )
    seq = read_sequence(tmp_path / "h.mhd")
    np.testing.assert_array_equal(seq.images, imgs.astype("u2"))
    assert seq.timestamps[1] == 2.5 and np.isnan(seq.timestamps[0])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            b"ObjectType = Image\nNDims = 3\nDimSize = 4 3\nElementType = MET_UCHAR\n"
            b"ElementDataFile = LOCAL\n",
            "NDims",
        ),
        (b"NDims = 3\nDimSize = 4 3 2\nElementType = MET_WHAT\nElementDataFile = LOCAL\n", "ElementType"),
        (b"NDims = 3\nDimSize = 4 x 2\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n", "DimSize"),
        (b"NDims = 3\nDimSize = 4 3 2\nElementType = MET_UCHAR\n", "ElementDataFile"),
        (b"NDims = 3\nDimSize = 4 3 2\nElementType = MET_UCHAR\nElementDataFile = LOCAL\nabc", "bytes"),
        (
            b"NDims = 3\nDimSize = 4 3 2\nElementType = MET_UCHAR\nCompressedData = True\n"
            b"ElementDataFile = LOCAL\n" + b"x" * 30,
            "zlib",
        ),
        (
            b"NDims = 3\nDimSize = 1 1 2\nElementType = MET_UCHAR\nSeq_Frame0005_Timestamp = 1\n"
            b"ElementDataFile = LOCAL\nab",
            "Seq_Frame0005",
        ),
        (b"NRRD0004\ntype: float\nsizes: 2 2\ndimension: 2\nencoding: raw\n\nab", "bytes"),
        (b"NRRD0004\ntype: complex\nsizes: 2 2\ndimension: 2\n\n", "type"),
    ],
)
def test_bad_headers(text: bytes, match: str) -> None:
    with pytest.raises(UserError, match=match):
        parse_sequence_bytes(text, name="bad.mha")


def test_bad_transform_value() -> None:
    text = (
        b"NDims = 3\nDimSize = 1 1 1\nElementType = MET_UCHAR\n"
        b"Seq_Frame0000_ProbeToTrackerTransform = 1 2 3\n"
        b"ElementDataFile = LOCAL\na"
    )
    seq = parse_sequence_bytes(text, name="t.mha")
    with pytest.raises(UserError, match="Seq_Frame0000_ProbeToTrackerTransform is not 16 numbers"):
        seq.transform("ProbeToTracker")
