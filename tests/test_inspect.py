"""``mlrecon inspect``: the JSON contract, digests, the table, recovered files."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from mlrecon.cli import main
from mlrecon.cli.inspect import format_table, summarize
from mlrecon.io import mcap_io
from mlrecon.runtime import messages as m


def record(path: Path, *, chunk_size: int = 4096, compression: str = "zstd", n: int = 90) -> None:
    with mcap_io.Recorder(path, chunk_size=chunk_size, compression=compression, flush_interval_s=None) as rec:
        rec.add_metadata("mlrecon.run", {"pipeline": "p.yaml"})
        for i in range(n):
            t = 1_000_000_000 + i * 33_333_333
            rec.write("/camera/color", t, m.Image(np.full((6, 8, 3), i % 256, np.uint8), "rgb8"))
            if i % 3 == 0:
                rec.write("/probe/pose/tracked", t + 1000, m.Pose(np.eye(4)))
        rec.channel_id("/silent", "mlrecon.Text")


def test_json_shape_and_values(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "r.mcap"
    record(path)
    assert main(["inspect", str(path), "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object on stdout
    info = json.loads(out)
    assert info["summary"] is True and info["recovered"] is False
    assert set(info["channels"]) == {"/camera/color", "/probe/pose/tracked", "/silent"}
    for c in info["channels"].values():
        assert set(c) == {"schema", "count", "start_ns", "end_ns", "rate_hz", "sha256"}
        assert isinstance(c["count"], int) and isinstance(c["rate_hz"], float) and len(c["sha256"]) == 64
    color = info["channels"]["/camera/color"]
    assert color["schema"] == "foxglove.RawImage" and color["count"] == 90
    assert color["start_ns"] == 1_000_000_000 and color["end_ns"] == 1_000_000_000 + 89 * 33_333_333
    assert color["rate_hz"] == pytest.approx(30.0, rel=1e-6)
    pose = info["channels"]["/probe/pose/tracked"]
    assert pose["count"] == 30 and pose["rate_hz"] == pytest.approx(10.0, rel=1e-6)
    assert info["channels"]["/silent"]["count"] == 0
    assert info["metadata"] == {"mlrecon.run": {"pipeline": "p.yaml"}}

    # the digest is sha256 over the payload bytes in log-time order, checked against the mcap library
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for _, _ch, msg in make_reader(f).iter_messages(topics=["/camera/color"], log_time_order=True):
            h.update(msg.data)
    assert color["sha256"] == h.hexdigest()


def test_digests_ignore_chunking_and_compression_but_see_one_changed_byte(tmp_path: Path) -> None:
    record(tmp_path / "a.mcap", chunk_size=1000, compression="lz4")
    record(tmp_path / "b.mcap", chunk_size=1 << 20, compression="none")
    a, b = summarize(tmp_path / "a.mcap"), summarize(tmp_path / "b.mcap")
    assert {k: v["sha256"] for k, v in a["channels"].items()} == {
        k: v["sha256"] for k, v in b["channels"].items()
    }
    with mcap_io.Recorder(tmp_path / "c.mcap") as rec:
        for i in range(90):
            t = 1_000_000_000 + i * 33_333_333
            img = np.full((6, 8, 3), i % 256, np.uint8)
            if i == 50:
                img[0, 0, 0] ^= 1
            rec.write("/camera/color", t, m.Image(img, "rgb8"))
    c = summarize(tmp_path / "c.mcap")
    assert c["channels"]["/camera/color"]["sha256"] != a["channels"]["/camera/color"]["sha256"]


def test_table_is_aligned(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    record(path)
    text = format_table(summarize(path))
    lines = text.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("channel"))
    rows = lines[head : head + 4]
    assert [r.split()[0] for r in rows] == ["channel", "/camera/color", "/probe/pose/tracked", "/silent"]
    # right-aligned numeric columns end at the same character position in every row
    end_of_count = rows[0].index("count") + len("count")
    assert all(r[end_of_count - 1] != " " and r[end_of_count] == " " for r in rows)
    assert rows[0].index("schema") == rows[1].index("foxglove.RawImage")
    assert "summary   yes" in text


def test_truncated_file_is_inspected_with_summary_false(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "r.mcap"
    record(path, chunk_size=800)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert main(["inspect", str(cut), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["summary"] is False and info["recovered"] is True
    assert 0 < info["channels"]["/camera/color"]["count"] < 90
    assert info["damage"]["tail_lost_bytes"] > 0
    assert any("no readable summary" in w for w in info["warnings"])
    assert main(["inspect", str(cut)]) == 0
    assert "no (recovered" in capsys.readouterr().out


def test_out_of_order_messages_are_counted(tmp_path: Path) -> None:
    path = tmp_path / "ooo.mcap"
    with mcap_io.Recorder(path) as rec:
        for t in [10, 20, 15, 30, 30, 25, 40]:
            rec.write("/x", t, m.Scalar(t))
    info = summarize(path)
    assert info["out_of_order"] == {"/x": 2}
    assert info["channels"]["/x"]["start_ns"] == 10 and info["channels"]["/x"]["end_ns"] == 40
    assert "out of order" in format_table(info)
