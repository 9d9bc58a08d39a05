"""Temporal calibration: line detection, principal motion, coarse-to-fine lag, PLUS data, MCAP, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file

from mlrecon.calib.temporal import estimate_lag, line_position, principal_motion_signal, scanline_peak
from mlrecon.cli import main
from mlrecon.errors import UserError
from mlrecon.io.mcap_io import Recorder
from mlrecon.runtime.messages import Image, Pose

PLUS_TRACKER_LAG_S = -0.0648266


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
    for row in (20.0, 47.3, 71.8):
        assert line_position(line_frame(row)) == pytest.approx(row, abs=0.3)
    assert line_position(np.zeros((40, 40), np.uint8)) is None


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
    assert main(["calibrate", "temporal", "--fixed", str(fixed), "--moving", str(moving), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert abs(r["lag_s"] - PLUS_TRACKER_LAG_S) <= 0.002
    assert r["us_lag_s"] == -r["lag_s"] and r["fixed_frames_with_line"] == 201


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
    assert (
        main(
            [
                "calibrate",
                "temporal",
                "--fixed",
                str(tmp_path / "r.mcap"),
                "--moving",
                str(tmp_path / "r.mcap"),
                "--json",
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    assert r["us_lag_s"] == pytest.approx(0.061, abs=0.002)
    assert r["moving_source"] == "/tracker/probe_to_reference"
    out = tmp_path / "lag.yaml"
    args = [
        "calibrate",
        "temporal",
        "--fixed",
        str(tmp_path / "r.mcap"),
        "--moving",
        str(tmp_path / "r.mcap"),
    ]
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
