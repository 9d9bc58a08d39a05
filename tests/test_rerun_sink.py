"""RerunSink and ``mlrecon view``: written to an .rrd and read back with Rerun's own reader."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from mlrecon.cli import main
from mlrecon.errors import UserError
from mlrecon.io import mcap_io
from mlrecon.runtime import messages as m
from mlrecon.runtime.rerun_sink import RerunSink, entity_path, us_plane_quad, volume_points

K = np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]])
T_P_I = np.array([[2e-4, 0, 0, -0.0064], [0, 0, 0, 0], [0, 2e-4, 0, 0.0], [0, 0, 0, 1]])  # v along +z (axial)


def pose(z: float) -> m.Pose:
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, z)
    return m.Pose(T)


def stream() -> list[tuple[str, int, object]]:
    """A short scene in the default channel layout, every payload type once or more."""
    out: list[tuple[str, int, object]] = []
    for i in range(4):
        t = 2_000_000_000 + i * 33_000_000
        out += [
            ("/camera/calibration", t, m.CameraInfo(K, 64, 48)),
            ("/camera/color", t, m.Image(np.full((48, 64, 3), 40 * i, np.uint8), "rgb8", "camera")),
            ("/camera/depth", t, m.Image(np.full((48, 64), 0.4, np.float32), "32FC1", "camera")),
            (
                "/probe/mask",
                t,
                m.Image(np.where(np.arange(64) > 30, 255, 0).astype(np.uint8)[None].repeat(48, 0)),
            ),
            ("/calibration/image_to_probe", t, m.Calibration(T_P_I, 0.02, 3e-4, "test")),
            ("/probe/pose/tracked", t, pose(0.3) if i != 2 else m.Pose.missing()),
            ("/probe/pose/refined", t, pose(0.31)),
            ("/us/image", t + 1, m.Image(np.full((32, 64), 100, np.uint8), "mono8", "image")),
            ("/truth/labels", t + 1, m.Image(np.zeros((32, 64), np.uint8), "mono8", "image")),
            (
                "/probe/divergence",
                t,
                m.DivergenceCheck(np.array([0, 0, 0.3]), np.array([0, 0.01, 0.3]), 0.01, 0.02, False),
            ),
            ("/runtime/stats", t, m.StageStats("track", i, i, 0, 0.001, 0.002)),
            ("/eval/ape_m", t, m.Scalar(0.001 * i, "ape_m")),
            ("/log", t, m.Text(f"frame {i}")),
            ("/tf", t, m.Transform(np.eye(4), "camera", "table")),
        ]
    vol = np.zeros((4, 5, 6), np.uint8)
    vol[1, 2, 3] = 200
    out.append(("/volume", 2_200_000_000, m.Volume(vol, np.full(3, 1e-3), np.array([0.0, 0.0, 0.3]))))
    return out


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """entity -> component column -> values (one list entry per logged row), plus the log_time column."""
    cols: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name == "log_time":
                cols[chunk.entity_path][name] += batch.column(name).cast(pa.int64()).to_pylist()
            elif ":" in name:
                cols[chunk.entity_path][name] += batch.column(name).to_pylist()
    return cols


def test_every_channel_has_its_entity_and_archetype(tmp_path: Path) -> None:
    rrd = tmp_path / "scene.rrd"
    with RerunSink(rrd_path=rrd, recording_id="test") as sink:
        for topic, t, p in stream():
            sink.log(topic, t, p)
    assert sink.skipped == {}
    cols = read_rrd(rrd)
    expect = {
        "/camera": "Pinhole:image_from_camera",
        "/camera/color": "Image:buffer",
        "/camera/depth": "DepthImage:meter",
        "/probe/mask": "SegmentationImage:buffer",
        "/truth/labels": "SegmentationImage:buffer",
        "/us/image": "Image:buffer",
        "/probe/pose/tracked": "Transform3D:translation",
        "/probe/pose/refined": "TransformAxes3D:axis_length",
        "/probe/divergence/centroids": "Points3D:positions",
        "/probe/divergence/distance_m": "Scalars:scalars",
        "/probe/divergence/threshold_m": "Scalars:scalars",
        "/runtime/stats/track/latency_p99_s": "Scalars:scalars",
        "/eval/ape_m": "Scalars:scalars",
        "/log": "TextLog:text",
        "/tf": "Transform3D:mat3x3",
        "/volume": "Points3D:positions",
        "/calibration/image_to_probe/lag_s": "Scalars:scalars",
    }
    for ent, comp in expect.items():
        assert comp in cols[ent], (ent, sorted(cols[ent]))
    # depth is in metres, times are the log times on the "log_time" timeline
    assert cols["/camera/depth"]["DepthImage:meter"][0] == pytest.approx([1.0])
    assert cols["/camera/color"]["log_time"] == [2_000_000_000 + i * 33_000_000 for i in range(4)]
    assert cols["/us/image"]["log_time"] == [2_000_000_001 + i * 33_000_000 for i in range(4)]
    # the pinhole carries K
    kk = np.array(cols["/camera"]["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # stored column-major
    np.testing.assert_allclose(kk, K)
    # the invalid tracked pose is a flat clear at its log time (Rerun deprecates recursive ones)
    assert np.ravel(cols["/probe/pose/tracked"]["Clear:is_recursive"]).tolist() == [False]
    # the volume cloud holds the one non-zero voxel at origin + index * spacing
    pts = np.array(cols["/volume"]["Points3D:positions"][0])
    np.testing.assert_allclose(pts, [[0.003, 0.002, 0.301]], atol=1e-7)
    # a blueprint was stored with the recording
    assert RrdReader(rrd).blueprints()


def test_us_plane_is_drawn_under_the_preferred_pose_at_its_calibrated_place(tmp_path: Path) -> None:
    rrd = tmp_path / "us.rrd"
    with RerunSink(rrd_path=rrd) as sink:
        for topic, t, p in stream():
            sink.log(topic, t, p)
    cols = read_rrd(rrd)
    assert "/probe/pose/tracked/us_plane" not in cols  # refined outranks tracked
    quad = cols["/probe/pose/refined/us_plane"]
    assert len(quad["Mesh3D:vertex_positions"]) == 4
    corners = np.array(quad["Mesh3D:vertex_positions"][0])
    np.testing.assert_allclose(corners, us_plane_quad(T_P_I, 64, 32)[0], atol=1e-7)
    # the face is at z = 0 in the probe frame and the far edge is 32 px * 0.2 mm deep along +z
    assert corners[:2, 2] == pytest.approx([-1e-4, -1e-4]) and corners[2:, 2] == pytest.approx(
        [0.0063, 0.0063]
    )
    assert quad["Mesh3D:albedo_texture_buffer"]


def test_quad_and_volume_helpers() -> None:
    pts, tex = us_plane_quad(np.eye(4), 10, 5)
    np.testing.assert_allclose(pts[:, :2], [[-0.5, -0.5], [9.5, -0.5], [9.5, 4.5], [-0.5, 4.5]])
    assert tex.tolist() == [[0, 0], [1, 0], [1, 1], [0, 1]]
    vol = m.Volume(np.ones((20, 20, 20), np.uint8), np.full(3, 1e-3), np.zeros(3))
    pos, grey = volume_points(vol, max_points=1000)
    assert 0 < len(pos) <= 1000 and grey.max() == 255
    assert entity_path("/camera/color") == "camera/color"


def test_unknown_or_malformed_payloads_are_counted_not_raised() -> None:
    sink = RerunSink()
    sink.log("/weird", 0, object())
    sink.log("/camera/color", 0, m.Image(np.zeros((4, 4, 2), np.uint8), "rgb8"))  # two channels for rgb8
    sink.log("/camera/color", 1, m.Image(np.zeros((4, 4, 3), np.uint8), "rgb8"))
    sink.close()
    assert sink.skipped == {"/weird": 1}
    assert sink.failed["/camera/color"][0] == 1 and sink.counts == {"/camera/color": 1}


def test_view_writes_an_rrd_of_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec_path = tmp_path / "scene.mcap"
    with mcap_io.Recorder(rec_path) as rec:
        for topic, t, p in stream():
            rec.write(topic, t, p)
    rrd = tmp_path / "scene.rrd"
    assert main(["view", str(rec_path), "--rrd", str(rrd), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["messages"]["/camera/color"] == 4 and result["rrd"] == str(rrd)
    cols = read_rrd(rrd)
    assert "Image:buffer" in cols["/camera/color"] and "Pinhole:resolution" in cols["/camera"]
    assert main(["view", str(rec_path), "--rrd", str(rrd), "--topic", "/nope"]) == 2
    assert "no channel /nope" in capsys.readouterr().err


def test_spawn_without_a_display_is_one_sentence(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    from mlrecon.errors import UserError

    with pytest.raises(UserError, match="no display .* use --rrd FILE"):
        RerunSink(spawn=True)


def test_us_quad_is_moved_back_by_the_lag_to_where_the_frame_was_acquired(tmp_path: Path) -> None:
    from mlrecon.runtime.rerun_sink import pose_at

    rrd = tmp_path / "lag.rrd"
    with RerunSink(rrd_path=rrd) as sink:
        sink.log("/calibration/image_to_probe", 0, m.Calibration(T_P_I, 0.05))  # 50 ms lag
        for i in range(11):  # the probe moves +1 cm along camera z every 100 ms
            sink.log("/probe/pose/tracked", i * 100_000_000, pose(0.30 + 0.01 * i))
        sink.log("/us/image", 1_000_000_000, m.Image(np.full((32, 64), 9, np.uint8)))
    quad = np.array(read_rrd(rrd)["/probe/pose/tracked/us_plane"]["Mesh3D:vertex_positions"][0])
    expected = us_plane_quad(T_P_I, 64, 32)[0] + np.array([0, 0, -0.005])  # pose at 0.95 s is 5 mm behind
    np.testing.assert_allclose(quad, expected, atol=1e-6)
    hist = [(0, pose(0.3).T), (100, pose(0.4).T), (200, None)]
    assert pose_at(hist, 50)[2, 3] == pytest.approx(0.35)  # type: ignore[index]
    assert pose_at(hist, 150) is None and pose_at(hist, -1) is None and pose_at(hist, 100)[2, 3] == 0.4  # type: ignore[index]


def test_probe_mesh_is_drawn_at_each_pose_and_hidden_while_missing(tmp_path: Path) -> None:
    from mlrecon.render.mesh import make_linear_probe

    mesh = make_linear_probe()
    rrd = tmp_path / "mesh.rrd"
    with RerunSink(rrd_path=rrd, probe_mesh=mesh) as sink:
        for topic, t, p in stream():
            sink.log(topic, t, p)
    cols = read_rrd(rrd)
    tracked = cols["/probe/pose/tracked/probe"]
    # tracked is valid, valid, missing, valid: drawn at the first pose, and again after the gap only
    assert len(tracked["Mesh3D:vertex_positions"]) == 2
    verts = np.array(tracked["Mesh3D:vertex_positions"][0])
    assert verts.shape == (3 * len(mesh.faces), 3)
    np.testing.assert_allclose(verts, mesh.vertices[mesh.faces].reshape(-1, 3), atol=1e-6)
    colors = np.array(tracked["Mesh3D:vertex_colors"][0], dtype=np.uint64)
    assert len(np.unique(colors)) > 1  # the parts keep their colours (shell, lens, cable, ridge)
    assert len(cols["/probe/pose/refined/probe"]["Mesh3D:vertex_positions"]) == 1
    # the gap clears the mesh entity itself (one flat clear), not through a recursive clear of the pose
    assert np.ravel(tracked["Clear:is_recursive"]).tolist() == [False]
    assert "Clear:is_recursive" not in cols["/probe/pose/refined/probe"]  # refined had no gap


def test_view_draws_the_probe_mesh_the_simulated_recording_names(tmp_path: Path) -> None:
    from mlrecon.cli.view import GENERATED_MESH, recording_probe_mesh

    rec_path = tmp_path / "scene.mcap"
    with mcap_io.Recorder(rec_path) as rec:
        for topic, t, p in stream():
            rec.write(topic, t, p)
        rec.add_metadata("scene", {"probe_mesh": GENERATED_MESH})
    mesh, note = recording_probe_mesh(rec_path)
    assert mesh is not None and note == ""
    rrd = tmp_path / "scene.rrd"
    assert main(["view", str(rec_path), "--rrd", str(rrd)]) == 0
    assert "Mesh3D:vertex_positions" in read_rrd(rrd)["/probe/pose/refined/probe"]
    # a recording naming a mesh file that is gone: axes only, and a warning that says so
    gone = tmp_path / "gone.mcap"
    with mcap_io.Recorder(gone) as rec:
        rec.write("/probe/pose/tracked", 0, pose(0.3))
        rec.add_metadata("scene", {"probe_mesh": str(tmp_path / "nowhere.stl")})
    mesh, note = recording_probe_mesh(gone)
    assert mesh is None and "nowhere.stl" in note
    with pytest.raises(UserError, match="--probe-mesh"):
        recording_probe_mesh(gone, tmp_path / "missing.stl")
