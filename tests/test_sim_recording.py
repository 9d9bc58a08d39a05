"""Simulated recordings: determinism, channels, lag, truth consistency, faults, calibration scenes, CLI."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from mlrecon.cli import main
from mlrecon.geometry.transforms import invert
from mlrecon.io.mcap_io import read, read_metadata, read_raw
from mlrecon.render.mesh import make_linear_probe, save_stl
from mlrecon.sim.recording import SimConfig, Simulation, labels_path_for, write_recording

SMALL = dict(width=160, height=120, seconds=2.0)


def digests(path: Path) -> dict[str, str]:
    h: dict[str, hashlib._Hash] = {}
    for topic, _schema, t, data in read_raw(path):
        d = h.setdefault(topic, hashlib.sha256())
        d.update(t.to_bytes(8, "little"))
        d.update(data)
    return {k: v.hexdigest() for k, v in h.items()}


@pytest.fixture(scope="module")
def rec(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("sim") / "a.mcap"
    summary = write_recording(
        SimConfig(phantom="B", mode="back-and-forth", seed=3, **SMALL), out, write_labels=False
    )
    return out, summary


def test_same_seed_same_bytes(rec: tuple[Path, dict], tmp_path: Path) -> None:
    out, _ = rec
    again = tmp_path / "b.mcap"
    write_recording(SimConfig(phantom="B", mode="back-and-forth", seed=3, **SMALL), again, write_labels=False)
    assert digests(out) == digests(again)
    other = tmp_path / "c.mcap"
    write_recording(SimConfig(phantom="B", mode="back-and-forth", seed=4, **SMALL), other, write_labels=False)
    d1, d2 = digests(out), digests(other)
    assert d1["/camera/color"] != d2["/camera/color"] and d1["/us/image"] != d2["/us/image"]


def test_channels_rates_and_lag(rec: tuple[Path, dict]) -> None:
    out, summary = rec
    msgs = summary["messages"]
    assert msgs["/camera/color"] == msgs["/camera/depth"] == msgs["/truth/probe_pose"] == 60
    assert msgs["/us/image"] == msgs["/truth/labels"] == msgs["/truth/us_probe_pose"]
    assert 38 <= msgs["/us/image"] <= 40
    times: dict[str, list[int]] = {}
    payloads: dict[str, list] = {}
    for topic, t, p in read(out):
        times.setdefault(topic, []).append(t)
        payloads.setdefault(topic, []).append(p)
    us_t = np.array(times["/us/image"])
    # Log time = acquisition (multiples of 1/20 s) + 30 ms.
    assert np.allclose((us_t - 30_000_000) % 50_000_000, 0)
    assert times["/truth/labels"] == times["/us/image"]
    cal = payloads["/truth/image_to_probe"][0]
    assert cal.lag_s == pytest.approx(0.03)
    assert payloads["/truth/us_lag"][0].value == pytest.approx(0.03)
    color, depth = payloads["/camera/color"][0], payloads["/camera/depth"][0]
    assert color.encoding == "rgb8" and color.data.shape == (120, 160, 3)
    assert depth.encoding == "32FC1" and depth.data.dtype == np.float32
    d = depth.data[depth.data > 0]
    assert 0.3 < np.median(d) < 1.0  # a table 0.5-0.8 m away
    assert np.allclose(np.round(d * 1000) / 1000, d, atol=1e-6)  # 1 mm quantisation
    us = payloads["/us/image"][0]
    assert us.encoding == "mono8" and us.data.shape == payloads["/truth/labels"][0].data.shape
    md = read_metadata(out)["scene"]
    assert md["seed"] == "3" and md["phantom"] == "B" and md["mode"] == "back-and-forth"
    assert md["resolution"] == "160x120" and len(md["probe_mesh_sha256"]) == 64


def test_us_pose_is_pose_at_acquisition(rec: tuple[Path, dict]) -> None:
    out, _ = rec
    cam = {t: p.T for topic, t, p in read(out, ["/truth/probe_pose"])}
    us = {t: p.T for topic, t, p in read(out, ["/truth/us_probe_pose"])}
    # Acquisition at k/20 s coincides with a camera frame every 3rd camera frame (k/20 = 3j/60... = j/10 s).
    hits = 0
    for t_log, T in us.items():
        t_acq = t_log - 30_000_000
        if t_acq in cam:
            assert np.allclose(cam[t_acq], T, atol=1e-9)
            hits += 1
    assert hits >= 10


def test_labels_match_phantom_and_probe_visible(rec: tuple[Path, dict]) -> None:
    out, _ = rec
    sim = Simulation(SimConfig(phantom="B", mode="back-and-forth", seed=3, **SMALL))
    assert sim.phantom is not None
    T_C_Ph = next(p.T for _, _, p in read(out, ["/truth/phantom_pose"]))
    T_P_I = next(p.image_to_probe for _, _, p in read(out, ["/truth/image_to_probe"]))
    labels = [(t, p.data) for _, t, p in read(out, ["/truth/labels"])]
    poses = {t: p.T for _, t, p in read(out, ["/truth/us_probe_pose"])}
    t, lab = labels[len(labels) // 2]
    T_Ph_I = invert(T_C_Ph) @ poses[t] @ T_P_I
    v, u = np.mgrid[0 : lab.shape[0], 0 : lab.shape[1]]
    pix = np.stack([u, v, np.zeros_like(u), np.ones_like(u)], -1).astype(float)
    pts = (pix @ T_Ph_I.T)[..., :3]
    expect, _ = sim.phantom.labels_at(pts)
    assert np.array_equal(expect, lab)
    assert (lab == 1).mean() > 0.5  # the probe is on the tissue
    vis = [p.value for _, _, p in read(out, ["/truth/probe_visibility"])]
    assert np.median(vis) > 0.2
    masks = [p.data for _, _, p in read(out, ["/truth/probe_mask"])]
    assert masks[0].dtype == np.uint8 and set(np.unique(masks[0])) <= {0, 255} and masks[0].any()


def test_faults_marked(tmp_path: Path) -> None:
    out = tmp_path / "f.mcap"
    cfg = SimConfig(
        phantom="A", seed=1, width=160, height=120, seconds=9.0, faults=("occlusion", "out-of-view")
    )
    write_recording(cfg, out, write_labels=False)
    md = read_metadata(out)["scene"]
    events = json.loads(md["fault_events"])
    assert {e["kind"] for e in events} == {"occlusion", "out-of-view"}
    rows = [json.loads(p.text) for _, _, p in read(out, ["/truth/faults"])]
    for kind in ("occlusion", "out-of-view"):
        ev = next(e for e in events if e["kind"] == kind)
        mid = [r for r in rows if abs(r["t"] - 0.5 * (ev["t0"] + ev["t1"])) < 0.1]
        assert mid and all(kind in r["active"] for r in mid)
        assert all(r["hidden"] for r in mid), (kind, mid)
    normal = [r for r in rows if not r["active"] and r["t"] < 1.4]
    assert normal and not any(r["hidden"] for r in normal)


def test_labels_volume_beside_recording(tmp_path: Path) -> None:
    from mlrecon.io.volume_io import read_volume

    out = tmp_path / "v.mcap"
    res = write_recording(
        SimConfig(phantom="C", seed=2, width=96, height=72, seconds=0.5, label_spacing=0.002), out
    )
    lp = labels_path_for(out)
    assert res["labels"] == str(lp) and lp.name == "v.labels.nrrd"
    vol = read_volume(lp)
    assert np.allclose(vol.spacing, 0.002)
    counts = np.bincount(vol.data.ravel(), minlength=4)
    assert counts[1] > 0 and counts[2] > 0  # tissue and lesions


def test_custom_probe_mesh(tmp_path: Path) -> None:
    # A probe of another size, posed arbitrarily in its STL: the face is found and the image sized to it.
    probe = make_linear_probe(face_width=0.03, face_thickness=0.014, head_length=0.025, handle_length=0.07)
    from mlrecon.geometry.transforms import make_T, so3_exp

    stl = tmp_path / "p.stl"
    save_stl(
        stl, probe.transformed(make_T(so3_exp(np.array([0.3, -1.2, 0.4])), np.array([0.01, 0.2, -0.05])))
    )
    sim = Simulation(SimConfig(probe_mesh=str(stl), seed=5, **SMALL))
    assert sim.probe.us.width_m == pytest.approx(0.9 * 0.03, rel=0.05)  # 90 % of the 30 mm head
    v = sim.probe.mesh.vertices
    assert v[:, 2].max() == pytest.approx(0.0, abs=1e-9) and v[:, 2].min() < -0.1
    assert sim.metadata()["probe_mesh_sha256"] == hashlib.sha256(stl.read_bytes()).hexdigest()


def test_l14_5_probe(plus_dir: Path) -> None:
    sim = Simulation(SimConfig(probe_mesh=str(plus_dir / "Probe_L14-5_38_lowres.stl"), seed=1, **SMALL))
    assert 0.03 < sim.probe.us.width_m <= 0.038
    n = 0
    for topic, _t, p in sim.messages():
        if topic == "/truth/probe_visibility":
            n += 1
            assert 0.0 <= p.value <= 1.0
            if n == 3:
                break


def test_nwire_scene_dots_at_truth(tmp_path: Path) -> None:
    out = tmp_path / "n.mcap"
    res = write_recording(SimConfig(scene="nwire", seconds=1.0, seed=2), out)
    assert "labels" not in res
    assert res["messages"]["/tracker/probe_to_reference"] == 30
    imgs = [p.data for _, _, p in read(out, ["/us/image"])]
    pts = [json.loads(p.text) for _, _, p in read(out, ["/truth/nwire_points"])]
    img, pp = imgs[5], pts[5]
    inside = [q for q in pp if 3 <= q["u"] < img.shape[1] - 3 and 3 <= q["v"] < img.shape[0] - 3]
    assert len(inside) >= 6
    for q in inside:
        u, v = int(round(q["u"])), int(round(q["v"]))
        assert img[v - 2 : v + 3, u - 2 : u + 3].max() > 200  # a bright dot at the true crossing
    assert np.median(img) < 60  # water is dark
    T_P_I = next(p.image_to_probe for _, _, p in read(out, ["/truth/image_to_probe"]))
    assert abs(np.linalg.norm(T_P_I[:3, 0]) - 0.038 / 256) < 1e-9


def test_water_tank_line_moves(tmp_path: Path) -> None:
    out = tmp_path / "w.mcap"
    write_recording(SimConfig(scene="water-tank", seconds=2.0, seed=1), out)
    rows = []
    for _, _, p in read(out, ["/us/image"]):
        prof = p.data.astype(float).mean(axis=1)
        rows.append(int(np.argmax(prof)))
    rows_a = np.array(rows)
    assert rows_a.max() - rows_a.min() > 20  # the bottom line moves (reciprocation of +-8 mm)
    poses = [p.T for _, _, p in read(out, ["/tracker/probe_to_reference"])]
    assert all(abs(T[2, 2] + 1) < 0.05 for T in poses)  # probe pointing down


def test_cli_simulate_json_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "c.mcap"
    rc = main(
        [
            "simulate",
            "--seconds",
            "0.4",
            "--resolution",
            "96x72",
            "--seed",
            "1",
            "--no-labels",
            "--out",
            str(out),
            "--json",
        ]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["messages"]["/camera/color"] == 12 and "realtime_ratio" in res
    assert main(["simulate", "--resolution", "big", "--out", str(out)]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
    assert main(["simulate", "--faults", "smoke", "--out", str(out)]) == 2
    assert "fault" in capsys.readouterr().err
    assert main(["simulate", "--probe-mesh", str(tmp_path / "none.stl"), "--out", str(out)]) == 2
    assert (
        main(["simulate", "--seconds", "2", "--faults", "occlusion,out-of-view,rapid", "--out", str(out)])
        == 2
    )
    assert "too short" in capsys.readouterr().err


def test_inspect_digests_identical(
    rec: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = rec
    again = tmp_path / "again.mcap"
    write_recording(SimConfig(phantom="B", mode="back-and-forth", seed=3, **SMALL), again, write_labels=False)
    digests_ = []
    for p in (out, again):
        assert main(["inspect", str(p), "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        digests_.append({k: v["sha256"] for k, v in info["channels"].items()})
    assert digests_[0] == digests_[1] and len(digests_[0]) >= 15
