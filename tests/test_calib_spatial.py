"""N-wire spatial calibration: geometry, fitting, PLUS agreement, segmentation, CLI and bad input."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file
from test_calib_synth import (
    CLIP,
    SPACING,
    T_REF_PHANTOM,
    corner_distance_mm,
    phantom,
    phantom_xml,
    synthetic_sequence,
)

from mlrecon.calib import spatial as sp
from mlrecon.calib.fcal import calibrate_spatial, relative_transform, segment_sequence
from mlrecon.calib.nwire import NWireGeometry
from mlrecon.calib.pattern_match import match_pattern
from mlrecon.calib.wire_segmentation import SegmentationParams, find_dots, line_filter
from mlrecon.cli import main
from mlrecon.errors import UserError
from mlrecon.io.plus_config import parse_config, read_config
from mlrecon.io.plus_sequence import read_sequence, write_sequence

PLUS_MATRIX = np.array(
    [
        [-0.000519165, 0.0744587, 0.000837223, 11.2137],
        [-0.0803067, -6.68987e-005, 0.00174527, 48.4162],
        [0.00181709, -0.000804192, 0.0773718, -0.398993],
        [0, 0, 0, 1],
    ]
)
PLUS_CLIP_CORNERS = np.array([[27, 27], [793, 27], [27, 589], [793, 589]], float)


def _plus_segmented(root: ET.Element, section: str) -> dict[int, np.ndarray | None]:
    out: dict[int, np.ndarray | None] = {}
    for fr in root.find(f".//{section}").findall("Frame"):  # type: ignore[union-attr]
        if fr.get("SegmentationStatus") != "OK":
            out[int(fr.get("Index", "-1"))] = None
            continue
        pts = [[float(v) for v in p.get("Position", "").split()[:2]] for p in fr.find("SegmentedPoints")]  # type: ignore[union-attr]
        out[int(fr.get("Index", "-1"))] = np.array(pts).reshape(3, 3, 2)
    return out


# ------------------------------------------------------------------------------------- geometry & fitting


def test_nwire_intersections_from_config(plus_dir: Path) -> None:
    cfg = read_config(plus_file("PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"))
    g = NWireGeometry.from_phantom(cfg.require_phantom())
    # Diagonal 55,0 -> 35,40 meets x = 30 at y = 50 and x = 60 at y = -10 (z = 20).
    np.testing.assert_allclose(g.intersect_12[0], [30, 50, 20])
    np.testing.assert_allclose(g.intersect_32[0], [60, -10, 20])
    assert g.plane_distance_range_mm == (10.0, 20.0)


def test_bad_nwire_geometry_is_one_sentence() -> None:
    ph = phantom()
    w = ph.patterns[0].wires
    bent = type(ph.patterns[0])(
        (w[0], w[1], type(w[2])("x", np.array([60.0, 0, 20]), np.array([70.0, 40, 20])))
    )
    ph.patterns[0] = bent
    with pytest.raises(UserError, match="not parallel"):
        NWireGeometry.from_phantom(ph)


def test_fit_recovers_known_image_to_probe_with_outliers() -> None:
    seq, dots, g, t_true = synthetic_sequence(0, 0)  # geometry only
    rng = np.random.default_rng(5)
    from test_calib_synth import frame_poses, intersect_dots

    t_ph_img = frame_poses(60, rng)
    dots = intersect_dots(g, t_ph_img)
    t_probe_ph = np.linalg.inv(t_ph_img @ np.linalg.inv(t_true))
    noisy = dots + rng.normal(0, 0.3, dots.shape)
    noisy[3, 1, 1] += [40.0, 0.0]  # a gross segmentation error on one middle wire
    t_ref, t_lsq, outliers = sp.fit_and_refine(g, noisy, t_probe_ph)
    assert outliers[3] and outliers.sum() <= 5
    for t in (t_ref, t_lsq):
        assert corner_distance_mm(t, t_true).max() < 0.3
    exact, _, _ = sp.fit_and_refine(g, dots, t_probe_ph)
    assert corner_distance_mm(exact, t_true).max() < 1e-6


def test_outer_weight_by_cross_validation() -> None:
    _, _, g, t_true = synthetic_sequence(0, 0)
    rng = np.random.default_rng(9)
    from test_calib_synth import frame_poses, intersect_dots

    t_ph_img = frame_poses(60, rng)
    dots = intersect_dots(g, t_ph_img) + rng.normal(0, 0.3, (60, 3, 3, 2))
    t_probe_ph = np.linalg.inv(t_ph_img @ np.linalg.inv(t_true))
    w, scores = sp.select_outer_weight(g, dots, t_probe_ph)
    assert w in sp.OUTER_WEIGHTS and set(scores) == set(sp.OUTER_WEIGHTS)
    assert w == 0.0 or scores[w] == min(scores.values())
    t, t_lsq, _ = sp.fit_and_refine(g, dots, t_probe_ph, w)
    assert corner_distance_mm(t, t_true).max() < 0.3
    # Weight 0 is PLUS's least squares itself; too few frames to hold any out: 0 as well.
    t0, t_lsq0, _ = sp.fit_and_refine(g, dots, t_probe_ph, 0.0)
    assert np.array_equal(t0, t_lsq0)
    assert sp.select_outer_weight(g, dots[:12], t_probe_ph[:12]) == (0.0, {})


def test_plus_error_statistics_keeps_95_percent() -> None:
    e = np.concatenate([np.ones(95), np.full(5, 100.0)])
    mean, std, mx = sp.plus_error_statistics(e)
    assert (mean, std, mx) == (1.0, 0.0, 1.0)


def test_pre3d_and_lsq_reproduce_plus_on_its_segmentation(plus_dir: Path) -> None:
    """With PLUS's own segmented points, our PRE3D and least squares give PLUS's numbers."""
    cfg = read_config(plus_file("PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"))
    g = NWireGeometry.from_phantom(cfg.require_phantom())
    root = ET.parse(plus_file("FreehandCalibration3NWires_fCal2.0.results.xml")).getroot()
    t_ref_ph = cfg.transform("Phantom", "Reference")
    data = {}
    for section, name in (
        ("ValidationData", "fCal_Test_Validation_3NWires_fCal2.0.igs.mha"),
        ("CalibrationData", "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"),
    ):
        seq = read_sequence(plus_file(name))
        seg = _plus_segmented(root, section)
        idx = sorted(i for i, v in seg.items() if v is not None)
        t_ref_probe, ok = relative_transform(seq, "Probe", "Reference")
        assert ok[idx].all()
        dots = np.array([seg[i] for i in idx])
        data[section] = (dots, np.linalg.inv(t_ref_probe[idx]) @ t_ref_ph)
    vd, vp = data["ValidationData"]
    cd, cp = data["CalibrationData"]
    vmid = sp.middle_points_probe(g, vd, vp)
    mean, std, _ = sp.plus_error_statistics(sp.reprojection_errors_3d(PLUS_MATRIX, vd[:, :, 1], vmid))
    assert mean == pytest.approx(0.539932, abs=2e-5) and std == pytest.approx(0.223536, abs=2e-5)
    t_lsq, _ = sp.fit_image_to_probe_lsq(
        cd[:, :, 1].reshape(-1, 2), sp.middle_points_probe(g, cd, cp).reshape(-1, 3)
    )
    np.testing.assert_allclose(t_lsq, PLUS_MATRIX, atol=2e-5 * np.abs(PLUS_MATRIX).max())


# ------------------------------------------------------------------------------------------ segmentation


def test_diagonal_filters_match_2d_footprints() -> None:
    from scipy import ndimage

    img = np.random.default_rng(0).integers(0, 255, (30, 40)).astype(np.int16)
    b = 3
    fp = {45: np.fliplr(np.eye(2 * b + 1, dtype=bool)), 135: np.eye(2 * b + 1, dtype=bool)}
    for angle, f in fp.items():
        np.testing.assert_array_equal(
            line_filter(img, b, angle, "min"),
            ndimage.grey_erosion(img, footprint=f, mode="constant", cval=255),
        )
        np.testing.assert_array_equal(
            line_filter(img, b, angle, "max"),
            ndimage.grey_dilation(img, footprint=f, mode="constant", cval=0),
        )


def test_segmentation_finds_synthetic_dots_in_wire_order() -> None:
    seq, dots, g, _ = synthetic_sequence(4, 3)
    prm = SegmentationParams(spacing_mm_per_px=SPACING, clip_origin=CLIP[:2], clip_size=CLIP[2:])
    for i in range(4):
        m = match_pattern(find_dots(seq.images[i], prm), g, prm)
        assert m is not None
        assert np.abs(m - dots[i]).max() < 0.5


def test_segmentation_matches_plus_on_real_frames(plus_dir: Path) -> None:
    """Frames 96-105 of the fCal 2.0 calibration sweep (PLUS found 98-101 and 104 unsegmentable)."""
    cfg = read_config(plus_file("PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"))
    g = NWireGeometry.from_phantom(cfg.require_phantom())
    prm = SegmentationParams.from_config(cfg.segmentation)
    seq = read_sequence(plus_file("fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"))
    ref = _plus_segmented(
        ET.parse(plus_file("FreehandCalibration3NWires_fCal2.0.results.xml")).getroot(), "CalibrationData"
    )
    for i in range(96, 106):
        m = match_pattern(find_dots(seq.images[i], prm), g, prm)
        if ref[i] is None:
            assert m is None, f"frame {i}: PLUS found no pattern"
        else:
            assert m is not None, f"frame {i}: PLUS found the pattern"
            assert np.abs(m - ref[i]).max() < 1e-3


# ------------------------------------------------------------------------------------ whole calibration


def test_synthetic_calibration_end_to_end(tmp_path: Path) -> None:
    cal, _, _, t_true = synthetic_sequence(16, 11, blank=(2, 9))
    val, _, _, _ = synthetic_sequence(6, 12)
    cfg = parse_config(phantom_xml(phantom(), T_REF_PHANTOM, CLIP), name="synthetic.xml")
    r = calibrate_spatial(cfg, cal, val)
    assert r["frames_total"] == 16 and r["frames_segmented"] == 14
    skipped = r["frames_skipped"]
    assert isinstance(skipped, dict) and sum(skipped.values()) == 2
    assert set(skipped) <= {"too_few_dots", "no_pattern"}  # speckle-only frames
    t = np.array(r["image_to_probe"])
    assert corner_distance_mm(t, t_true).max() < 0.3
    assert r["pre3d_validation_mean_mm"] < 0.1  # type: ignore[operator]


def test_cli_spatial_on_synthetic_files_and_outputs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cal, _, _, t_true = synthetic_sequence(12, 21)
    val, _, _, _ = synthetic_sequence(4, 22)
    write_sequence(cal, tmp_path / "cal.igs.mha")
    write_sequence(val, tmp_path / "val.igs.nrrd")
    (tmp_path / "cfg.xml").write_text(phantom_xml(phantom(), T_REF_PHANTOM, CLIP))
    args = [
        "calibrate",
        "spatial",
        "--plus-config",
        str(tmp_path / "cfg.xml"),
        "--calibration",
        str(tmp_path / "cal.igs.mha"),
    ]
    args += ["--validation", str(tmp_path / "val.igs.nrrd")]
    assert main([*args, "--out", str(tmp_path / "out.yaml"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert {
        "image_to_probe",
        "pre3d_validation_mean_mm",
        "pre3d_validation_std_mm",
        "pre3d_calibration_mean_mm",
        "frames_total",
        "frames_segmented",
    } <= set(r)
    assert corner_distance_mm(np.array(r["image_to_probe"]), t_true).max() < 0.3
    assert "Transform" in r["plus_transform_element"] and 'From="Image"' in r["plus_transform_element"]
    from mlrecon.calib.calibration_file import load_calibration

    c = load_calibration(tmp_path / "out.yaml")
    np.testing.assert_allclose(c.image_to_probe[:3] * 1000, np.array(r["image_to_probe"])[:3])
    assert main([*args, "--out", str(tmp_path / "out.xml")]) == 0
    np.testing.assert_allclose(
        read_config(tmp_path / "out.xml").transform("Image", "Probe"),
        r["image_to_probe"],
        rtol=1e-6,
        atol=1e-9,
    )


def test_bad_inputs_give_one_sentence(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal, _, _, _ = synthetic_sequence(3, 31)
    write_sequence(cal, tmp_path / "cal.igs.mha")
    (tmp_path / "nophantom.xml").write_text(
        '<PlusConfiguration version="2.1"><CoordinateDefinitions/></PlusConfiguration>'
    )
    base = [
        "calibrate",
        "spatial",
        "--calibration",
        str(tmp_path / "cal.igs.mha"),
        "--validation",
        str(tmp_path / "cal.igs.mha"),
    ]
    assert main([*base, "--plus-config", str(tmp_path / "nophantom.xml")]) == 2
    err = capsys.readouterr().err.strip()
    assert "has no PhantomDefinition" in err and "\n" not in err
    # A sequence without the probe transform.
    for f in cal.frame_fields:
        del f["ProbeToTrackerTransform"], f["ProbeToTrackerTransformStatus"]
    write_sequence(cal, tmp_path / "noprobe.igs.mha")
    (tmp_path / "cfg.xml").write_text(phantom_xml(phantom(), T_REF_PHANTOM, CLIP))
    base[3] = base[5] = str(tmp_path / "noprobe.igs.mha")
    assert main([*base, "--plus-config", str(tmp_path / "cfg.xml")]) == 2
    err = capsys.readouterr().err.strip()
    assert "has no ProbeToReferenceTransform" in err and "\n" not in err
    assert main([*base, "--plus-config", str(tmp_path / "missing.xml")]) == 2


def test_segment_sequence_counts_reasons() -> None:
    seq, _, g, _ = synthetic_sequence(4, 41, blank=(1,))
    seq.frame_fields[2]["ProbeToTrackerTransformStatus"] = "INVALID"
    seq.frame_fields[3]["ImageStatus"] = "INVALID"
    prm = SegmentationParams(spacing_mm_per_px=SPACING, clip_origin=CLIP[:2], clip_size=CLIP[2:])
    s = segment_sequence(seq, g, prm, T_REF_PHANTOM)
    assert s.segmented == 1 and s.skipped["invalid_pose"] == 1 and s.skipped["invalid_image"] == 1
    assert s.skipped["too_few_dots"] + s.skipped["no_pattern"] == 1


@pytest.mark.slow
def test_fcal_2_0_against_plus_results(plus_dir: Path) -> None:
    """The whole fCal 2.0 data set: PRE3D <= PLUS's, ImageToProbe near PLUS's, PLUS's frames segmented."""
    cfg = read_config(plus_file("PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"))
    cal = read_sequence(plus_file("fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"))
    val = read_sequence(plus_file("fCal_Test_Validation_3NWires_fCal2.0.igs.mha"))
    r = calibrate_spatial(cfg, cal, val)
    assert r["pre3d_validation_mean_mm"] <= 0.540  # type: ignore[operator]
    # The outer-wire weight comes from cross-validation on the calibration frames, never the validation.
    scores = r["outer_wire_weight_cv_pre3d_mm"]
    assert set(scores) == {str(w) for w in sp.OUTER_WEIGHTS}  # type: ignore[arg-type]
    assert r["outer_wire_weight"] in sp.OUTER_WEIGHTS
    assert corner_distance_mm(np.array(r["image_to_probe"]), PLUS_MATRIX, PLUS_CLIP_CORNERS).max() < 0.5
    root = ET.parse(plus_file("FreehandCalibration3NWires_fCal2.0.results.xml")).getroot()
    plus_ok = {i for i, v in _plus_segmented(root, "CalibrationData").items() if v is not None}
    ours = set(r["segmented_frame_indices"])  # type: ignore[arg-type]
    assert len(plus_ok & ours) >= 0.95 * len(plus_ok)
    plus_val = {i for i, v in _plus_segmented(root, "ValidationData").items() if v is not None}
    assert len(plus_val & set(r["validation_segmented_frame_indices"])) >= 0.95 * len(plus_val)  # type: ignore[arg-type]


def test_two_nwire_phantom_from_config() -> None:
    """Nothing is specific to fCal 2.0: a 2-N-wire phantom 6 mm apart calibrates from its config too."""
    layers = (8.0, 2.0)
    cal, _, _, t_true = synthetic_sequence(14, 61, layers=layers)
    val, _, _, _ = synthetic_sequence(5, 62, layers=layers)
    cfg = parse_config(phantom_xml(phantom(layers), T_REF_PHANTOM, CLIP), name="two.xml")
    r = calibrate_spatial(cfg, cal, val)
    assert r["frames_segmented"] >= 12 and len(r["wire_names"]) == 6  # type: ignore[arg-type]
    assert corner_distance_mm(np.array(r["image_to_probe"]), t_true).max() < 0.3
