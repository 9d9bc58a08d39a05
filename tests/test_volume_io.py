"""Round trips and PLUS compatibility of mlrecon.io.volume_io."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file

from mlrecon.errors import UserError
from mlrecon.geometry.transforms import so3_exp
from mlrecon.io.volume_io import coverage_path, read_volume, write_volume
from mlrecon.runtime.messages import Volume


def _vol(dtype: str) -> Volume:
    rng = np.random.default_rng(3)
    data = (rng.random((4, 5, 6)) * 200).astype(dtype)
    return Volume(
        data=data,
        spacing=np.array([0.0005, 0.00025, 0.001]),
        origin=np.array([-0.0745217, 0.165573, 0.029072]),
        direction=so3_exp(np.array([0.1, -0.2, 0.3])),
    )


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
@pytest.mark.parametrize("dtype", ["uint8", "uint16", "float32"])
def test_round_trip(tmp_path: Path, suffix: str, dtype: str) -> None:
    v = _vol(dtype)
    cov = np.arange(v.data.size, dtype=np.uint16).reshape(v.data.shape)
    p = write_volume(tmp_path / f"v{suffix}", v, coverage=cov)
    r = read_volume(p)
    assert r.data.dtype == v.data.dtype
    np.testing.assert_array_equal(r.data, v.data)
    np.testing.assert_allclose(r.spacing, v.spacing, rtol=1e-9)
    np.testing.assert_allclose(r.origin, v.origin, atol=1e-12)
    np.testing.assert_allclose(r.direction, v.direction, atol=1e-9)
    c = read_volume(coverage_path(p))
    np.testing.assert_array_equal(c.data, cov)
    np.testing.assert_allclose(c.origin, v.origin, atol=1e-12)


def test_mha_header_is_in_mm_and_axis_ordered(tmp_path: Path) -> None:
    v = _vol("uint8")
    p = write_volume(tmp_path / "v.mha", v)
    head = p.read_bytes()[:600].decode("latin-1")
    assert "DimSize = 6 5 4" in head
    assert "ElementSpacing = 0.5 0.25 1" in head
    assert "Offset = -74.5217 165.573 29.072" in head
    # TransformMatrix lists the x axis first (ITK order): direction[:, 0].
    tm = next(line for line in head.splitlines() if line.startswith("TransformMatrix"))
    vals = np.array([float(x) for x in tm.split("=")[1].split()])
    np.testing.assert_allclose(vals[:3], v.direction[:, 0], atol=1e-9)


def test_nrrd_space_directions_scale_with_spacing(tmp_path: Path) -> None:
    v = _vol("uint8")
    v.direction = np.eye(3)
    p = write_volume(tmp_path / "v.nrrd", v)
    head = p.read_bytes()[:600].decode("latin-1")
    assert "space directions: (0.5,0,0) (0,0.25,0) (0,0,1)" in head
    assert "space: left-posterior-superior" in head


def test_bad_input(tmp_path: Path) -> None:
    v = _vol("uint8")
    with pytest.raises(UserError, match="must end in .mha or .nrrd"):
        write_volume(tmp_path / "v.vtk", v)
    with pytest.raises(UserError, match="3-D"):
        write_volume(tmp_path / "v.mha", Volume(np.zeros((2, 2), np.uint8), v.spacing, v.origin))
    bad = tmp_path / "bad.mha"
    bad.write_text(
        "ObjectType = Image\nNDims = 3\nDimSize = 10 10 10\nElementType = MET_UCHAR\n"
        "ElementDataFile = LOCAL\nxx"
    )
    with pytest.raises(UserError, match="needs 1000 bytes"):
        read_volume(bad)
    with pytest.raises(UserError, match="not found"):
        read_volume(tmp_path / "missing.nrrd")


def test_reads_plus_reference_volume() -> None:
    p = plus_file("vtkVolumeReconstructorTestNNMEANvolumeRef.mha")
    v = read_volume(p)
    assert v.data.shape == (105, 106, 147)
    assert v.data.dtype == np.uint8
    np.testing.assert_allclose(v.spacing, [0.0005] * 3)
    np.testing.assert_allclose(v.origin, [-0.0745217, 0.165573, 0.029072], atol=1e-9)
    assert 0 < np.count_nonzero(v.data) < v.data.size


def test_reads_compressed_plus_sequence_as_image_stack() -> None:
    p = plus_file("SpinePhantomFreehand.igs.mha")
    v = read_volume(p)
    assert v.data.shape[1:] == (616, 820)
    assert v.data.shape[0] == 21
