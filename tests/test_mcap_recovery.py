"""Crash recovery and damaged input: SIGKILL, truncation, corrupt chunks, bad schemas, non-MCAP files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer

from mlrecon.cli.inspect import summarize
from mlrecon.errors import UserError
from mlrecon.io import mcap_io
from mlrecon.io.mcap_recover import McapSource, RecordingWarning
from mlrecon.runtime import messages as m

REPO = Path(__file__).resolve().parents[1]


def quiet_read(path: Path | McapSource, **kw: object) -> list[tuple[str, int, object]]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        return list(mcap_io.read(path, **kw))  # type: ignore[arg-type]


def write_chunks(path: Path, n: int = 400, chunk_size: int = 1500, compression: str = "zstd") -> None:
    with mcap_io.Recorder(path, chunk_size=chunk_size, flush_interval_s=None, compression=compression) as rec:
        rec.add_metadata("run", {"seed": "1"})
        for i in range(n):
            rec.write("/us/image", i * 1_000_000, m.Image(np.full((4, 4), i % 256, np.uint8)))
            rec.write("/probe/pose/tracked", i * 1_000_000 + 1, m.Pose(np.eye(4)))


def chunk_table(path: Path) -> list[tuple[int, int, int]]:
    """(offset, length, message count) of every chunk, from the mcap library."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            count = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            out.append((ci.chunk_start_offset, ci.chunk_length, count))
    return out


# ----------------------------------------------------------------------------------------------------
# SIGKILL on a real writer process
# ----------------------------------------------------------------------------------------------------

_WRITER = r"""
import sys, time
import numpy as np
from mlrecon.io.mcap_io import Recorder
from mlrecon.runtime import messages as m
rec = Recorder(sys.argv[1])  # default settings: chunks close every 1 s (wall and log time)
print("ready", flush=True)
i = 0
while True:
    rec.write("/us/image", i * 10_000_000, m.Image(np.full((32, 32), i % 256, np.uint8)))
    print(i, time.monotonic(), flush=True)
    i += 1
    time.sleep(0.005)
"""


def test_sigkilled_writer_loses_at_most_the_last_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    t_start = time.monotonic()
    written: list[float] = []
    while time.monotonic() - t_start < 2.2:
        line = proc.stdout.readline()
        if not line:
            break
        written.append(float(line.split()[1]))
    proc.send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    proc.wait(timeout=10)
    written += [float(line.split()[1]) for line in proc.stdout.read().splitlines() if line.strip()]
    assert proc.returncode == -signal.SIGKILL
    assert len(written) > 100

    info = summarize(path)
    assert info["summary"] is False and info["recovered"] is True
    got = info["channels"]["/us/image"]["count"]
    # everything written more than a second (plus 0.5 s scheduling slack) before the kill is on disk
    must_have = sum(1 for t in written if t < t_kill - 1.0 - 0.5)
    assert got >= must_have > 0, (got, must_have, len(written))
    assert got <= len(written)
    # replay recovers the same messages, in order, as a prefix of what was written, with a warning
    with pytest.warns(RecordingWarning, match="no readable summary"):
        msgs = list(mcap_io.read(path))
    assert len(msgs) == got
    assert [t for _, t, _ in msgs] == [i * 10_000_000 for i in range(got)]


# ----------------------------------------------------------------------------------------------------
# Truncation
# ----------------------------------------------------------------------------------------------------


def test_truncated_files_recover_every_complete_chunk(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_chunks(full)
    data = full.read_bytes()
    table = chunk_table(full)
    assert len(table) > 5
    cut_file = tmp_path / "cut.mcap"
    cuts = sorted(
        {
            *range(9, len(data), max(1, len(data) // 60)),
            *(o + ln for o, ln, _ in table),
            *(o + ln - 1 for o, ln, _ in table),
            len(data) - 1,
        }
    )
    previous = 0
    for cut in cuts:
        cut_file.write_bytes(data[:cut])
        expected = sum(c for o, ln, c in table if o + ln <= cut)
        msgs = quiet_read(cut_file)
        assert len(msgs) == expected, cut
        assert len(msgs) >= previous
        previous = len(msgs)
        times = [t for _, t, _ in msgs]
        assert times == sorted(times)


def test_cut_inside_the_summary_recovers_everything(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_chunks(full, n=50)
    data = full.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:-30])  # footer gone
    with pytest.warns(RecordingWarning, match="recovered 100 messages"):
        src = McapSource(tmp_path / "cut.mcap")
    assert not src.report.summary and src.report.recovered
    assert len(quiet_read(src)) == 100
    assert src.read_metadata() == {"run": {"seed": "1"}}


# ----------------------------------------------------------------------------------------------------
# Corrupt chunks
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("with_summary", [True, False])
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_corrupt_chunk_is_skipped_and_counted(tmp_path: Path, with_summary: bool, compression: str) -> None:
    full = tmp_path / "full.mcap"
    write_chunks(full, compression=compression)
    table = chunk_table(full)
    data = bytearray(full.read_bytes())
    off, length, count = table[3]
    data[off + length - 20] ^= 0x5A  # a byte of compressed payload: bad compressed bytes or a bad CRC
    if not with_summary:
        data = data[: table[-1][0] + table[-1][1]]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(RecordingWarning, match="chunk at offset"):
        src = McapSource(bad)
        msgs = list(mcap_io.read(src))
    assert len(msgs) == 800 - count
    assert src.report.bad_chunks == 1
    # counted from the message indexes (the summary's, or those the recovery scan found after each chunk)
    assert src.report.skipped_messages == count
    info = summarize(bad)
    assert info["damage"]["bad_chunks"] == 1 and info["summary"] is with_summary
    assert sum(c["count"] for c in info["channels"].values()) == 800 - count


def test_mangled_chunk_header_resynchronises_on_the_next_chunk(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_chunks(full)
    table = chunk_table(full)
    data = bytearray(full.read_bytes()[: table[-1][0] + table[-1][1]])  # no summary: scan mode
    off, _, count = table[2]
    data[off + 1 : off + 9] = (2**40).to_bytes(8, "little")  # the record length now runs past the file
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    src = McapSource(bad)
    msgs = quiet_read(src)
    assert len(msgs) == 800 - count
    assert any("damaged" in w for w in src.report.warnings)


def test_corrupt_summary_falls_back_to_a_scan(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_chunks(full, n=60)
    data = bytearray(full.read_bytes())
    data[-60] ^= 0xFF  # inside the summary section
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(RecordingWarning, match="summary"):
        src = McapSource(bad)
    assert not src.report.summary
    assert len(quiet_read(src)) == 120


# ----------------------------------------------------------------------------------------------------
# Schemas
# ----------------------------------------------------------------------------------------------------


def foreign_file(path: Path) -> None:
    """A file from another tool: a ros2msg channel, a channel whose bytes lie about their schema, and ours."""
    scalar = mcap_io.file_descriptor_set(m.PbScalar)
    raw = mcap_io.file_descriptor_set(m.BY_SCHEMA["foxglove.RawImage"].proto)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ros = w.register_schema("std_msgs/String", "ros2msg", b"string data")
        ours = w.register_schema("mlrecon.Scalar", "protobuf", scalar)
        img = w.register_schema("foxglove.RawImage", "protobuf", raw)
        c_ros = w.register_channel("/chatter", "cdr", ros)
        c_ok = w.register_channel("/ok", "protobuf", ours)
        c_lie = w.register_channel("/liar", "protobuf", img)
        for i in range(10):
            w.add_message(c_ros, i, b"\x00\x01\x00\x00\x05\x00\x00\x00hello", i)
            w.add_message(c_ok, i, m.encode(m.Scalar(float(i)), i)[1], i)
            w.add_message(c_lie, i, m.encode(m.Scalar(float(i)), i)[1], i)
        w.finish()


def test_unknown_or_wrong_schema_is_skipped_with_a_count_or_raised_in_strict_mode(tmp_path: Path) -> None:
    path = tmp_path / "foreign.mcap"
    foreign_file(path)
    src = McapSource(path)
    with pytest.warns(RecordingWarning, match="did not decode"):
        got = list(mcap_io.read(src))
    assert [p.value for topic, _, p in got] == [float(i) for i in range(10)]  # type: ignore[attr-defined]
    assert src.report.decode_errors == 20
    assert len(list(mcap_io.read_raw(path))) == 30
    with pytest.raises(
        UserError, match=r"foreign.mcap: message on /chatter at log time 0 ns: unknown schema"
    ):
        list(mcap_io.read(path, strict=True))
    info = summarize(path)
    assert info["channels"]["/chatter"]["schema"] == "std_msgs/String"
    assert info["channels"]["/liar"]["count"] == 10


# ----------------------------------------------------------------------------------------------------
# Not MCAP at all
# ----------------------------------------------------------------------------------------------------


def test_non_mcap_inputs_give_one_sentence(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("hello, this is not a recording\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for p, pattern in [
        (text, "not an MCAP file"),
        (empty, "is empty"),
        (tmp_path / "missing.mcap", "no such"),
    ]:
        with pytest.raises(UserError, match=pattern) as e:
            list(mcap_io.read(p))
        assert str(p) in str(e.value) and "\n" not in str(e.value)
    magic_only = tmp_path / "magic.mcap"
    magic_only.write_bytes(b"\x89MCAP0\r\n")
    assert quiet_read(magic_only) == []


def test_cli_inspect_on_bad_input_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mlrecon.cli import main

    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"\x00" * 100)
    assert main(["inspect", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not an MCAP file" in err and str(bad) in err


_LIVE_GRAPH = """
stages:
  - name: cam
    uses: source.synthetic
    outputs: {color: /camera/color, depth: /camera/depth}
    params: {rate_hz: 30, duration_s: 0, width: 32, height: 24}
"""


def test_sigkilled_mlrecon_run_output_is_inspected_and_replayed(tmp_path: Path) -> None:
    """Issue 8: ``mlrecon run --live --output`` killed with SIGKILL loses at most about the last second."""
    graph = tmp_path / "live.yaml"
    graph.write_text(_LIVE_GRAPH)
    out = tmp_path / "live.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlrecon", "run", str(graph), "--live", "--no-input", "--output", str(out)],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 5_000):
            time.sleep(0.05)
        assert out.exists() and out.stat().st_size >= 5_000, "the run never recorded a chunk"
        t_recording = time.monotonic()  # the first chunk is on disk: messages have been flowing
        time.sleep(2.5)
        proc.send_signal(signal.SIGKILL)
        alive = time.monotonic() - t_recording
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    info = summarize(out)
    assert info["summary"] is False and info["recovered"] is True
    color = info["channels"]["/camera/color"]
    span_s = (color["end_ns"] - color["start_ns"]) / 1e9
    # live log time is device time: the recovered stream covers all but about the last second
    assert span_s >= alive - 1.0 - 0.5, (span_s, alive)
    assert color["count"] >= 0.5 * 30 * span_s  # live: a loaded machine may drop frames
    with pytest.warns(RecordingWarning, match="no readable summary"):
        n = sum(1 for topic, _, _ in mcap_io.read(out) if topic == "/camera/color")
    assert n == color["count"]


def test_unchunked_foreign_file_is_read_by_scanning(tmp_path: Path) -> None:
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        sid = w.register_schema("mlrecon.Scalar", "protobuf", mcap_io.file_descriptor_set(m.PbScalar))
        cid = w.register_channel("/x", "protobuf", sid)
        for t in [3, 1, 2, 5, 4]:
            w.add_message(cid, t, m.encode(m.Scalar(float(t)), t)[1], t)
        w.finish()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        src = McapSource(path)
        got = [(t, p.value) for _, t, p in mcap_io.read(src)]  # type: ignore[attr-defined]
    assert got == [(t, float(t)) for t in range(1, 6)]
    assert src.report.out_of_order == {"/x": 3}


def test_many_damaged_chunks_give_capped_warnings_and_one_total(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_chunks(full, n=600, chunk_size=600)
    table = chunk_table(full)
    assert len(table) > 30
    data = bytearray(full.read_bytes())
    for off, length, _ in table[:15]:
        data[off + length - 10] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RecordingWarning)
        src = McapSource(bad)
        n = sum(1 for _ in mcap_io.read(src))
    texts = [str(w.message) for w in caught]
    assert n == 1200 - sum(c for _, _, c in table[:15])
    assert sum("is damaged" in t for t in texts) == 10 and src.report.suppressed_warnings == 5
    assert any("15 damaged chunks" in t for t in texts)
    info = summarize(bad)
    assert info["damage"]["bad_chunks"] == 15 and any("15 damaged chunks" in w for w in info["warnings"])


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_a_flipped_byte_in_incompressible_data_is_caught(tmp_path: Path, compression: str) -> None:
    """Stored (raw) blocks decompress whatever their bytes: the frame checksum or the CRC must catch it."""
    path = tmp_path / "noise.mcap"
    rng = np.random.default_rng(1)
    with mcap_io.Recorder(path, compression=compression, chunk_size=20_000, flush_interval_s=None) as rec:
        for i in range(40):
            rec.write("/us/image", i, m.Image(rng.integers(0, 256, (64, 64), dtype=np.uint8)))
    table = chunk_table(path)
    data = bytearray(path.read_bytes())
    off, length, count = table[1]
    data[off + length // 2] ^= 0x01
    path.write_bytes(bytes(data))
    src = McapSource(path)
    assert len(quiet_read(src)) == 40 - count
    assert src.report.bad_chunks == 1
