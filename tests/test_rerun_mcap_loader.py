"""Rerun's own MCAP loader (what ``rerun REC.mcap`` uses) understands our recordings."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import pytest
from rerun.chunk import McapReader
from test_rerun_sink import stream

from mlrecon.io import mcap_io


def loaded(path: Path, **kw: object) -> dict[str, set[str]]:
    cols: dict[str, set[str]] = defaultdict(set)
    for chunk in McapReader(path, **kw).stream():  # type: ignore[arg-type]
        cols[chunk.entity_path].update(n for n in chunk.to_record_batch().schema.names if ":" in n)
    return cols


def test_rerun_mcap_loader_shows_images_poses_and_intrinsics(tmp_path: Path) -> None:
    path = tmp_path / "scene.mcap"
    with mcap_io.Recorder(path) as rec:
        for topic, t, p in stream():
            rec.write(topic, t, p)
    info = McapReader(path).info()
    assert info.summary_source == "embedded" and info.message_count == len(stream())
    cols = loaded(path)
    for ent in ("/camera/color", "/camera/depth", "/us/image", "/probe/mask"):
        assert "Image:buffer" in cols[ent], ent
    assert "Pinhole:image_from_camera" in cols["/camera/calibration"]
    for ent in ("/probe/pose/tracked", "/probe/pose/refined"):
        assert "InstancePoses3D:translations" in cols[ent], ent
    assert "Transform3D:translation" in cols["/tf"]
    # our own schemas arrive as decoded protobuf structs, not opaque bytes
    assert "mlrecon.DivergenceCheck:message" in cols["/probe/divergence"]


def test_rerun_mcap_loader_needs_recover_for_a_file_without_summary(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    rec = mcap_io.Recorder(path)
    for topic, t, p in stream():
        rec.write(topic, t, p)
    rec.flush()
    partial = path.read_bytes()
    rec.close()
    path.write_bytes(partial)
    with pytest.raises(ValueError, match="summary"):
        loaded(path)
    assert "Image:buffer" in loaded(path, recover=True)["/camera/color"]
