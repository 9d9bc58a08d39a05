"""Agreement with PLUS's VolumeReconstructor on its own data (../shared/data/plus, read in place)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import plus_file

from mlrecon.compound.plus_config import read_recon_config
from mlrecon.compound.plus_input import reconstruct_sequence
from mlrecon.io.volume_io import read_volume

CASES = {"NN_MEAN": "NNMEAN", "LN_MAXI": "LNMAXI"}


def _run(tag: str, backend: str = "numpy"):
    seq = plus_file("SpinePhantomFreehand.igs.mha")
    cfg = plus_file(f"PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_{tag}.xml")
    ref = read_volume(plus_file(f"vtkVolumeReconstructorTest{CASES[tag]}volumeRef.mha"))
    return reconstruct_sequence(seq, cfg, backend=backend), ref


def test_config_mapping() -> None:
    nn = read_recon_config(plus_file("PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml"))
    assert nn.interpolation == "nearest" and nn.compounding == "mean" and nn.fill_holes
    assert nn.hole_filling[0].type == "STICK" and nn.hole_filling[0].stick_length_limit == 9
    assert nn.clip_size == (820.0, 616.0) and nn.number_of_threads == 1 and nn.unknown_attributes == []
    assert ("Image", "Probe") in nn.coordinate_definitions
    ln = read_recon_config(plus_file("PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_LN_MAXI.xml"))
    assert ln.interpolation == "linear" and ln.compounding == "maximum" and not ln.fill_holes


def test_unknown_attribute_is_reported(tmp_path) -> None:
    src = plus_file("PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_LN_MAXI.xml").read_text()
    p = tmp_path / "c.xml"
    p.write_text(src.replace('NumberOfThreads="1"', 'NumberOfThreads="1" Bogus="3"'))
    assert read_recon_config(p).unknown_attributes == ["Bogus"]


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_ln_maxi_agrees_with_plus(backend: str) -> None:
    if backend == "opencl":
        pytest.importorskip("pyopencl")
    res, ref = _run("LN_MAXI", backend)
    a, b = res.volume.data.astype(int), ref.data.astype(int)
    assert a.shape == b.shape
    np.testing.assert_allclose(res.volume.origin, ref.origin, atol=1e-5)  # 0.01 mm
    np.testing.assert_allclose(res.volume.spacing, ref.spacing)
    assert np.mean(np.abs(a - b) <= 1) >= 0.99  # the criterion
    assert np.mean(a == b) >= 0.9999  # measured: identical voxel values


def test_nn_mean_agrees_with_plus() -> None:
    res, ref = _run("NN_MEAN")
    a, b = res.volume.data.astype(int), ref.data.astype(int)
    assert a.shape == b.shape
    np.testing.assert_allclose(res.volume.origin, ref.origin, atol=1e-5)
    assert np.mean(np.abs(a - b) <= 1) >= 0.99  # the criterion
    assert (
        np.mean(a == b) >= 0.9999
    )  # measured: identical (PLUS's 18.14 fixed point + truncating mean + STICK)


def test_other_plus_attributes_run(tmp_path) -> None:
    """Fan, clip rectangle, pixel rejection, skip interval, LATEST and chained hole filling are honoured."""
    src = plus_file("PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml").read_text()
    start, end = src.index("<VolumeReconstruction"), src.index("</VolumeReconstruction>")
    recon = """<VolumeReconstruction OutputSpacing="0.8 0.8 0.8"
      ClipRectangleOrigin="40 30" ClipRectangleSize="700 500"
      FanAnglesDeg="-25 25" FanOriginPixel="410 -50" FanRadiusStartPixel="80" FanRadiusStopPixel="560"
      Interpolation="LINEAR" CompoundingMode="LATEST" PixelRejectionThreshold="5" SkipInterval="2"
      Optimization="FULL" FillHoles="ON" NumberOfThreads="2">
      <HoleFilling>
        <HoleFillingElement Type="GAUSSIAN" Size="3" Stdev="0.7" MinimumKnownVoxelsRatio="0.3" />
        <HoleFillingElement Type="STICK" StickLengthLimit="5" NumberOfSticksToUse="2" />
      </HoleFilling>
    """
    cfg = tmp_path / "c.xml"
    cfg.write_text(src[:start] + recon + src[end:])
    seq = plus_file("SpinePhantomFreehand.igs.mha")
    res = reconstruct_sequence(seq, cfg)
    assert res.frames_used == 11 and res.warnings == []
    full = (147 * 0.5 / 0.8) * (106 * 0.5 / 0.8) * (105 * 0.5 / 0.8)  # unclipped extent at 0.8 mm
    assert res.volume.data.size < 0.9 * full  # the clip rectangle shrinks the extent
    np.testing.assert_allclose(res.volume.spacing, 0.0008)
    filled = np.count_nonzero(res.volume.data)
    hit = np.count_nonzero(res.coverage)
    assert filled > hit > 0
