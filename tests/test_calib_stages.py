"""Calibration stages in a graph (calibrate.static / .spatial / .temporal) and on simulated recordings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import plus_file
from test_calib_synth import CLIP, T_REF_PHANTOM, corner_distance_mm, phantom, phantom_xml, synthetic_sequence
from test_calib_temporal import _write_recording

from mlrecon.calib.calibration_file import save_yaml
from mlrecon.calib.fcal import relative_transform
from mlrecon.cli import main
from mlrecon.geometry.transforms import look_at
from mlrecon.io.mcap_io import Recorder, read
from mlrecon.runtime.messages import Calibration, Image, Pose, Scalar
from mlrecon.runtime.stage import StageConfigError, StageContext, registry


def _run(tmp_path: Path, graph: str, rec: Path) -> dict[str, list]:
    (tmp_path / "g.yaml").write_text(graph)
    out = tmp_path / "out.mcap"
    assert main(["run", str(tmp_path / "g.yaml"), "--input", str(rec), "--output", str(out)]) == 0
    got: dict[str, list] = {}
    for topic, t, payload in read(out):
        got.setdefault(topic, []).append((t, payload))
    return got


def test_static_stage_in_a_graph(tmp_path: Path) -> None:
    t_mm = np.array([[0.1, 0, 0, 5.0], [0, 0, -0.1, 2.0], [0, 0.1, 0, 0.0], [0, 0, 0, 1]])
    save_yaml(tmp_path / "cal.yaml", t_mm, error_mm=0.5, us_lag_s=0.02)
    with Recorder(tmp_path / "in.mcap") as rec:
        for k in range(3):
            rec.write("/us/image", 1_000_000_000 + k * 50_000_000, Image(np.zeros((4, 4), np.uint8)))
    graph = f"""
stages:
  - name: cal
    uses: calibrate.static
    inputs: {{trigger: /us/image}}
    outputs: {{calibration: /calibration/image_to_probe, lag: /calibration/us_lag}}
    params: {{file: {tmp_path / "cal.yaml"}}}
"""
    got = _run(tmp_path, graph, tmp_path / "in.mcap")
    ((t, c),) = got["/calibration/image_to_probe"]
    assert t == 1_000_000_000 and isinstance(c, Calibration)
    np.testing.assert_allclose(c.image_to_probe[:3, 3], [0.005, 0.002, 0.0])  # metres
    assert c.lag_s == pytest.approx(0.02) and c.error_m == pytest.approx(0.0005)
    assert got["/calibration/us_lag"][0][1].value == pytest.approx(0.02)


def test_static_stage_reads_plus_xml_and_reports_bad_files(plus_dir: Path, tmp_path: Path) -> None:
    cls = registry()["calibrate.static"]
    ctx = StageContext(name="cal", rng=np.random.default_rng(0))
    params = {
        "file": str(plus_file("PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml")),
        "image_frame": "Image",
        "probe_frame": "Probe",
        "lag_s": float("nan"),
    }
    st = cls(params, ctx)
    st.setup()
    (out_cal, out_lag) = st.finish()
    assert out_cal.log_time_ns == 0
    np.testing.assert_allclose(
        out_cal.payload.image_to_probe[0], [-1.57821e-06, 7.85919e-05, -8.03285e-06, 0.0153978]
    )
    assert not list(st.finish())  # once only
    bad = cls({**params, "file": str(tmp_path / "none.yaml")}, ctx)
    with pytest.raises(StageConfigError, match="no such calibration file"):
        bad.setup()


def test_temporal_stage_in_a_graph(tmp_path: Path) -> None:
    _write_recording(tmp_path / "in.mcap", 0.044)
    graph = """
stages:
  - name: lag
    uses: calibrate.temporal
    inputs: {image: /us/image, pose: /tracker/probe_to_reference}
    outputs: {lag: /calibration/us_lag}
"""
    got = _run(tmp_path, graph, tmp_path / "in.mcap")
    ((_t, s),) = got["/calibration/us_lag"]
    assert isinstance(s, Scalar) and s.value == pytest.approx(0.044, abs=0.002)


def test_spatial_stage_in_a_graph(tmp_path: Path) -> None:
    seq, _, _, t_true = synthetic_sequence(14, 51)
    t_ref_probe, _ = relative_transform(seq, "Probe", "Reference")
    with Recorder(tmp_path / "in.mcap") as rec:
        for i in range(len(seq)):
            t = 1_000_000_000 + i * 100_000_000
            T = t_ref_probe[i].copy()
            T[:3, 3] /= 1000.0
            u, s_, vt = np.linalg.svd(T[:3, :3])
            T[:3, :3] = u @ vt
            rec.write("/tracker/probe_to_reference", t, Pose(T, "reference"))
            rec.write("/us/image", t, Image(seq.images[i]))
    (tmp_path / "cfg.xml").write_text(phantom_xml(phantom(), T_REF_PHANTOM, CLIP))
    graph = f"""
stages:
  - name: nwire
    uses: calibrate.spatial
    inputs: {{image: /us/image, pose: /tracker/probe_to_reference}}
    outputs: {{calibration: /calibration/image_to_probe}}
    params: {{plus_config: {tmp_path / "cfg.xml"}, validation_every: 4}}
"""
    got = _run(tmp_path, graph, tmp_path / "in.mcap")
    ((_t, c),) = got["/calibration/image_to_probe"]
    t_mm = c.image_to_probe.copy()
    t_mm[:3] *= 1000
    assert corner_distance_mm(t_mm, t_true).max() < 0.3
    assert c.error_m < 0.0002


# ------------------------------------------------------------------------ simulator recordings with truth


def _truth(path: Path) -> Calibration:
    (c,) = [p for _, _, p in read(path, ["/truth/image_to_probe"])]
    return c


@pytest.mark.slow
def test_simulated_nwire_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "nw.mcap"
    assert main(["simulate", "--scene", "nwire", "--seconds", "5", "--seed", "7", "--out", str(rec)]) == 0
    capsys.readouterr()
    truth = _truth(rec)
    args = ["calibrate", "spatial", "--plus-config", "mlrecon/sim/data/fcal_2.0_phantom_definition.xml"]
    args += ["--calibration", str(rec), "--validation", str(rec), "--phantom-is-reference"]
    args += ["--lag", str(truth.lag_s), "--json"]
    assert main(args) == 0
    r = json.loads(capsys.readouterr().out)
    t_true = truth.image_to_probe.copy()
    t_true[:3] *= 1000
    h, w = next(p for _, _, p in read(rec, ["/us/image"])).data.shape
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    assert corner_distance_mm(np.array(r["image_to_probe"]), t_true, corners).max() < 0.3
    assert r["frames_segmented"] >= 0.3 * r["frames_total"]


@pytest.mark.slow
def test_simulated_water_tank_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "wt.mcap"
    assert (
        main(
            [
                "simulate",
                "--scene",
                "water-tank",
                "--seconds",
                "6",
                "--seed",
                "3",
                "--us-lag",
                "0.052",
                "--out",
                str(rec),
            ]
        )
        == 0
    )
    capsys.readouterr()
    (lag,) = [p.value for _, _, p in read(rec, ["/truth/us_lag"])]
    assert main(["calibrate", "temporal", "--fixed", str(rec), "--moving", str(rec), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert abs(r["us_lag_s"] - lag) <= 0.002


def camera_tracked_recording(src: Path, dst: Path, noise_m: float, seed: int) -> None:
    """The paper's temporal case from a water-tank recording: /us/image kept, the tracker's T_Ref_P turned
    into camera-tracked poses /probe/pose/tracked = T_C_Ref T_Ref_P (fixed T_C_Ref, frame "camera") with
    RGB-D-tracking-like position jitter; a few poses are marked missing as after a lost track."""
    rng = np.random.default_rng(seed)
    t_w_c = look_at(np.array([0.3, -0.4, 0.5]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    t_c_ref = np.linalg.inv(t_w_c)
    with Recorder(dst) as rec:
        for topic, t, payload in read(src, ["/us/image", "/tracker/probe_to_reference", "/truth/us_lag"]):
            if topic == "/tracker/probe_to_reference":
                T = t_c_ref @ np.asarray(payload.T)
                T[:3, 3] += rng.normal(0.0, noise_m, 3)
                rec.write("/probe/pose/tracked", t, Pose(T, "camera", valid=rng.random() > 0.03))
            else:
                rec.write(topic, t, payload)


def test_camera_tracked_poses_against_us_stream(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`calibrate temporal --moving-channel /probe/pose/tracked`: camera-frame poses vs the B-mode stream."""
    wt = tmp_path / "wt.mcap"
    sim = ["simulate", "--scene", "water-tank", "--seconds", "6", "--seed", "5", "--us-lag", "0.047"]
    assert main([*sim, "--out", str(wt)]) == 0
    capsys.readouterr()
    rec = tmp_path / "tracked.mcap"
    camera_tracked_recording(wt, rec, noise_m=0.0002, seed=1)
    (lag,) = [p.value for _, _, p in read(rec, ["/truth/us_lag"])]
    args = ["calibrate", "temporal", "--fixed", str(rec), "--moving", str(rec)]
    assert main([*args, "--moving-channel", "/probe/pose/tracked", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["moving_source"] == "/probe/pose/tracked" and abs(r["us_lag_s"] - lag) <= 0.002
    # Without --moving-channel the tracked channel is found by default too.
    assert main([*args, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["us_lag_s"] == r["us_lag_s"]
