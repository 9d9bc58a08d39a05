"""PLUS configuration XML: coordinate definitions, phantom, segmentation, volume reconstruction."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file

from mlrecon.errors import UserError
from mlrecon.io.plus_config import parse_config, read_config, transform_element_text, write_calibration


def test_volume_reconstruction_only(plus_dir: Path) -> None:
    cfg = read_config(plus_file("PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml"))
    m = cfg.coordinate_definitions[("Image", "Probe")]
    np.testing.assert_allclose(m[0], [-0.00157821, 0.0785919, -0.00803285, 15.3978])
    np.testing.assert_allclose(m[3], [0, 0, 0, 1])
    assert cfg.transform_attributes[("Image", "Probe")]["Error"] == "1.68149"
    vr = cfg.volume_reconstruction
    assert vr["OutputSpacing"] == "0.5 0.5 0.5"
    assert vr["Interpolation"] == "NEAREST_NEIGHBOR" and vr["CompoundingMode"] == "MEAN"
    assert vr["ClipRectangleSize"] == "820 616"
    assert ("HoleFillingElement", {"Type": "STICK", "StickLengthLimit": "9", "NumberOfSticksToUse": "1"}) in (
        cfg.volume_reconstruction_children
    )
    # Inverse and chained lookups.
    np.testing.assert_allclose(cfg.transform("Probe", "Image") @ m, np.eye(4), atol=1e-9)
    lm = read_config(plus_file("PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_LN_MAXI.xml"))
    assert lm.volume_reconstruction["CompoundingMode"] == "MAXIMUM"
    assert cfg.phantom is None
    with pytest.raises(UserError, match="no PhantomDefinition"):
        cfg.require_phantom()


def test_spatial_calibration_config(plus_dir: Path) -> None:
    cfg = read_config(plus_file("PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"))
    ph = cfg.require_phantom()
    ends = ph.wire_endpoints()
    assert ends.shape == (3, 3, 2, 3)
    np.testing.assert_allclose(ends[0, 1], [[55, 0, 20], [35, 40, 20]])
    assert ph.patterns[2].wires[0].name == "1:H5_h5"
    seg = cfg.segmentation
    np.testing.assert_allclose(seg["ClipRectangleOrigin"], [27, 27])  # type: ignore[arg-type]
    assert seg["ApproximateSpacingMmPerPixel"] == pytest.approx(0.078)
    assert seg["UseOriginalImageIntensityForDotIntensityScore"] == "FALSE"
    # Image -> TransducerOrigin chains two definitions.
    chain = cfg.transform("Image", "TransducerOrigin")
    np.testing.assert_allclose(chain @ [410, 0, 0, 1], [0, 5 * 0.0744856, 0, 1], atol=1e-9)
    with pytest.raises(UserError, match="no Transform linking Image to Probe"):
        cfg.transform("Image", "Probe")


def test_bad_configs() -> None:
    with pytest.raises(UserError, match="well-formed"):
        parse_config("<PlusConfiguration>", name="a.xml")
    with pytest.raises(UserError, match="Matrix has 3 numbers"):
        parse_config(
            '<P><CoordinateDefinitions><Transform From="A" To="B" Matrix="1 2 3"/>'
            "</CoordinateDefinitions></P>"
        )
    with pytest.raises(UserError, match="expected 3"):
        parse_config(
            '<P><PhantomDefinition><Geometry><Pattern Type="NWire">'
            '<Wire EndPointFront="0 0 0" EndPointBack="0 1 0"/></Pattern></Geometry></PhantomDefinition></P>'
        )


def test_write_calibration_round_trip(tmp_path: Path) -> None:
    m = np.array([[0.1, 0, 0, 5], [0, 0.1, 0, -2], [0, 0, 0.1, 3.5], [0, 0, 0, 1]])
    text = transform_element_text(m, error=0.54, date="121426_183000")
    el = ET.fromstring(text)
    assert el.get("From") == "Image" and el.get("To") == "Probe" and el.get("Error") == "0.54"
    out = write_calibration(tmp_path / "c.xml", m, error=0.5)
    cfg = read_config(out)
    np.testing.assert_allclose(cfg.coordinate_definitions[("Image", "Probe")], m)
    assert float(cfg.transform_attributes[("Image", "Probe")]["Error"]) == 0.5
