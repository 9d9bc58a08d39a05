"""Temporal calibration: line detection, principal motion, coarse-to-fine lag, PLUS data, MCAP, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file

from mlrecon.calib.fcal import images_mf, relative_transform
from mlrecon.calib.temporal import (
    estimate_lag,
    fit_line_ransac,
    lag_from_poses,
    line_position,
    line_position_signal,
    principal_motion_signal,
    scanline_peak,
)
from mlrecon.cli import main
from mlrecon.cli.calibrate_temporal import plus_temporal_settings
from mlrecon.errors import UserError
from mlrecon.io.mcap_io import Recorder
from mlrecon.io.plus_sequence import read_sequence
from mlrecon.runtime.messages import Image, Pose

PLUS_TRACKER_LAG_S = -0.0648266
PLUS_CALIBRATION_ERROR = 25.0423  # TemporalCalibrationResultsBaseline.xml; PLUS's test allows +-1.0


def motion(t: np.ndarray) -> np.ndarray:
    """A quasi-periodic up-and-down motion (mm): two incommensurate periods."""
    return 8 * np.sin(2 * np.pi * t / 1.6) + 2 * np.sin(2 * np.pi * t / 0.7 + 0.4)


def line_frame(row: float, tilt: float = 0.05, w: int = 120, h: int = 100, seed: int = 0) -> np.ndarray:
    """A bright, slightly tilted line at ``row`` (middle column) over speckle."""
    rng = np.random.default_rng(seed)
    img = rng.gamma(1.5, 4.0, (h, w))
    rows = np.arange(h)[:, None]
    centre = row + tilt * (np.arange(w)[None, :] - w / 2)
    img += 200 * np.exp(-((rows - centre) ** 2) / (2 * 1.5**2))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_scanline_peak_and_line_position() -> None:
    p = np.zeros(50)
    p[10:13] = [50, 100, 50]
    p[30:36] = 90  # larger area wins
    assert scanline_peak(p) == pytest.approx(32.5)
    assert scanline_peak(np.zeros(5)) is None
    # PLUS's rules: a peak still open at the end of the scanline does not count; pixels equal to the
    # threshold neither extend nor close a peak (the centre of gravity stops at them).
    q = np.zeros(40)
    q[5:8] = 60
    q[30:40] = 100
    assert scanline_peak(q) == pytest.approx(6.0)
    r = np.zeros(30)
    r[10:13] = [80, 100, 50]
    r[13:15] = 90
    assert scanline_peak(r) == pytest.approx((10 * 80 + 11 * 100) / 180)
    for row in (20.0, 47.3, 71.8):
        assert line_position(line_frame(row)) == pytest.approx(row, abs=0.3)
    assert line_position(np.zeros((40, 40), np.uint8)) is None


def test_ransac_line_ignores_outliers() -> None:
    x = np.arange(0, 400, 10.0)
    y = 100 + 0.1 * x
    y[[3, 17, 30]] += [40, -25, 60]  # reverberations / speckle peaks
    centre, direction = fit_line_ransac(np.stack([x, y], axis=1))  # type: ignore[misc]
    assert direction[0] > 0 and direction[1] / direction[0] == pytest.approx(0.1, abs=1e-9)
    assert centre[1] - 0.1 * centre[0] == pytest.approx(100, abs=1e-9)
    assert fit_line_ransac(np.zeros((1, 2))) is None


def test_principal_motion_is_the_main_axis() -> None:
    t = np.linspace(0, 10, 500)
    axis = np.array([0.2, -0.3, 0.93])
    axis /= np.linalg.norm(axis)
    pos = np.outer(motion(t), axis) + np.random.default_rng(1).normal(0, 0.05, (500, 3)) + [10, 20, 30]
    s = principal_motion_signal(pos)
    assert abs(np.corrcoef(s, motion(t))[0, 1]) > 0.999


@pytest.mark.parametrize("lag", [-0.4123, 0.0, 0.0871, 1.3])
def test_estimate_lag_recovers_known_lag(lag: float) -> None:
    tf = np.arange(0, 20, 1 / 12.0)  # video at 12 Hz
    tm = np.arange(-3, 23, 1 / 40.0)  # tracker at 40 Hz
    fixed = 300 - 3.0 * motion(tf)  # line rows move against the probe (inverted)
    moving = motion(tm - lag)  # moving(t + lag) = motion(t)
    r = estimate_lag(tf, fixed, tm, moving, max_lag_s=2.0)
    assert r.lag_s == pytest.approx(lag, abs=0.0015)
    assert r.inverted and r.correlation > 0.99


def test_estimate_lag_bad_signals() -> None:
    t = np.linspace(0, 5, 50)
    with pytest.raises(UserError, match="does not vary"):
        estimate_lag(t, np.ones(50), t, np.sin(t))
    with pytest.raises(UserError, match="at least 4 samples"):
        estimate_lag(t[:2], t[:2], t, t)


def test_water_tank_against_plus(plus_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fixed = plus_file("WaterTankBottomTranslationVideoBuffer.igs.mha")
    moving = plus_file("WaterTankBottomTranslationTrackerBuffer.igs.mha")
    config = plus_file("PlusDeviceSet_fCal_Sim_TemporalCalibration.xml")
    args = ["calibrate", "temporal", "--fixed", str(fixed), "--moving", str(moving), "--json"]
    assert main([*args, "--plus-config", str(config)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert abs(r["lag_s"] - PLUS_TRACKER_LAG_S) <= 0.002
    assert r["us_lag_s"] == -r["lag_s"] and r["fixed_frames_with_line"] == 201
    # The temporal algorithm's own rectangle, not <Segmentation>'s N-wire one (215 41 368 510).
    assert r["clip"] == [27, 27, 766, 562] and r["max_lag_s"] == 2.0


def test_water_tank_variants_agree_with_plus(plus_dir: Path) -> None:
    """Whole frame and the config's rectangle, default and PLUS-exact alignment: all within 2 ms of PLUS."""
    v = read_sequence(plus_file("WaterTankBottomTranslationVideoBuffer.igs.mha"))
    tr = read_sequence(plus_file("WaterTankBottomTranslationTrackerBuffer.igs.mha"))
    clip, config_lag = plus_temporal_settings(
        str(plus_file("PlusDeviceSet_fCal_Sim_TemporalCalibration.xml"))
    )
    assert clip == (27, 27, 766, 562) and config_lag is None
    m, ok = relative_transform(tr, "Probe", "Reference")
    pt, pos = tr.timestamps[ok], m[ok, :3, 3]
    frames = images_mf(v)
    for c in (None, clip):
        ft, fv = line_position_signal(frames, v.timestamps, c)
        assert len(ft) == 201
        exact = lag_from_poses(ft, fv, pt, pos, 0.5, 0.001, plus_compatible=True)
        # PLUS's definition reproduces its TrackerLagSec to the printed digits and its CalibrationError
        # within its own regression tolerance.
        assert exact.lag_s == pytest.approx(PLUS_TRACKER_LAG_S, abs=1e-6)
        assert exact.rms_error == pytest.approx(PLUS_CALIBRATION_ERROR, abs=1.0)
        for max_lag in (0.5, 2.0):
            r = lag_from_poses(ft, fv, pt, pos, max_lag, 0.001)
            assert abs(r.lag_s - PLUS_TRACKER_LAG_S) <= 0.002 and r.correlation > 0.95
    # PLUS's shrunk-and-clamped moving range breaks for long searches; the default does not.
    assert abs(lag_from_poses(ft, fv, pt, pos, 2.0, 0.001, True).lag_s - PLUS_TRACKER_LAG_S) > 0.1


def _write_recording(path: Path, us_lag: float, seconds: float = 12.0) -> None:
    """/us/image frames of a line moving with the probe, logged ``us_lag`` late; poses on time."""
    with Recorder(path) as rec:
        for t in np.arange(0, seconds, 1 / 30):
            T = np.eye(4)
            T[:3, 3] = [0.01, 0.02, 0.05 + motion(t) / 1000]
            rec.write("/tracker/probe_to_reference", int(t * 1e9), Pose(T, "reference"))
        for k, t in enumerate(np.arange(0.1, seconds - 0.1, 1 / 15)):
            rec.write("/us/image", int((t + us_lag) * 1e9), Image(line_frame(50 - 2.5 * motion(t), seed=k)))


def test_mcap_inputs_and_channel_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_recording(tmp_path / "r.mcap", 0.061)
    args = [
        "calibrate",
        "temporal",
        "--fixed",
        str(tmp_path / "r.mcap"),
        "--moving",
        str(tmp_path / "r.mcap"),
    ]
    assert main([*args, "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["us_lag_s"] == pytest.approx(0.061, abs=0.002)
    assert r["moving_source"] == "/tracker/probe_to_reference"
    out = tmp_path / "lag.yaml"
    assert main([*args, "--moving-channel", "/probe/pose/tracked"]) == 2
    err = capsys.readouterr().err
    assert "/probe/pose/tracked" in err and "\n" not in err.strip()
    assert main([*args, "--fixed-channel", "/camera/color"]) == 2
    assert "no Image messages on /camera/color" in capsys.readouterr().err
    assert main([*args, "--out", str(out)]) == 0
    from mlrecon.calib.calibration_file import load_calibration

    (tmp_path / "sp.yaml").write_text(
        out.read_text() + "image_to_probe_mm: [[0.1,0,0,1],[0,0.1,0,2],[0,0,0.1,3],[0,0,0,1]]\n"
    )
    c = load_calibration(tmp_path / "sp.yaml")
    assert c.lag_s == pytest.approx(0.061, abs=0.002)
    assert main([*args, "--clip", "0", "0", "0", "5"]) == 2


def test_plus_config_temporal_element(tmp_path: Path) -> None:
    """The rectangle and max lag come from the temporal element (new or old name), never <Segmentation>."""
    seg = '<Segmentation ClipRectangleOrigin="215 41" ClipRectangleSize="368 510" />'
    new = (
        '<vtkPlusTemporalCalibrationAlgo ClipRectangleOrigin="5 6" ClipRectangleSize="70 80" '
        'MaximumMovingLagSec="0.7" />'
    )
    cases = {
        "new.xml": (f"<PlusConfiguration>{seg}{new}</PlusConfiguration>", ((5, 6, 70, 80), 0.7)),
        "none.xml": (f"<PlusConfiguration>{seg}</PlusConfiguration>", (None, None)),
    }
    for name, (xml, expected) in cases.items():
        (tmp_path / name).write_text(xml)
        assert plus_temporal_settings(str(tmp_path / name)) == expected
    (tmp_path / "bad.xml").write_text(
        '<PlusConfiguration><vtkTemporalCalibrationAlgo ClipRectangleOrigin="a b" ClipRectangleSize="1 2"/>'
        "</PlusConfiguration>"
    )
    with pytest.raises(UserError, match="ClipRectangleOrigin"):
        plus_temporal_settings(str(tmp_path / "bad.xml"))
