"""Recorder / reader: round trips, determinism, chunk flushing, ordering, filters, interoperability."""

from __future__ import annotations

import io
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from mlrecon.errors import UserError
from mlrecon.io import mcap_io
from mlrecon.io.mcap_recover import McapSource, RecordingWarning
from mlrecon.runtime import messages as m


def payloads() -> dict[str, object]:
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = (0.01, -0.02, 0.35)
    return {
        "/camera/color": m.Image(np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3), "rgb8", "camera"),
        "/camera/depth": m.Image(np.array([[0.0, 0.5], [1.25, 3.0]], np.float32), "32FC1", "camera"),
        "/us/image": m.Image(np.arange(20, dtype=np.uint8).reshape(4, 5), "mono8", "image"),
        "/depth16": m.Image(np.array([[1, 65535]], np.uint16), "16UC1"),
        "/camera/calibration": m.CameraInfo(
            np.array([[600.0, 0, 320], [0, 610, 240], [0, 0, 1]]), 640, 480, np.array([0.1, -0.01, 0, 0, 0])
        ),
        "/probe/pose/tracked": m.Pose(T),
        "/probe/pose/refined": m.Pose.missing(),
        "/tf": m.Transform(T, "camera", "probe"),
        "/calibration/image_to_probe": m.Calibration(np.diag([1e-4, 2e-4, 1.0, 1.0]), 0.031, 4e-4, "nwire"),
        "/probe/divergence": m.DivergenceCheck(
            np.array([0, 0, 0.3]), np.array([0.01, 0, 0.3]), 0.01, 0.02, False, True, ""
        ),
        "/volume": m.Volume(
            np.arange(24, dtype=np.uint16).reshape(2, 3, 4),
            np.array([1e-3, 2e-3, 3e-3]),
            np.array([0.1, 0.2, 0.3]),
            np.eye(3)[[1, 0, 2]],
            "reference",
        ),
        "/runtime/stats": m.StageStats("track", 100, 99, 1, 0.002, 0.01, 2),
        "/metric": m.Scalar(0.25, "ape_m"),
        "/log": m.Text('{"event": "start"}'),
    }


def assert_payload_equal(a: object, b: object) -> None:
    assert type(a) is type(b)
    for field in a.__dataclass_fields__:  # type: ignore[attr-defined]
        x, y = getattr(a, field), getattr(b, field)
        if isinstance(x, np.ndarray):
            if field == "T" and not getattr(a, "valid", True):
                continue
            np.testing.assert_allclose(np.asarray(y), x, rtol=0, atol=1e-12)
            if field == "data":
                assert np.asarray(y).dtype == x.dtype and np.asarray(y).shape == x.shape
        elif isinstance(x, float) and np.isnan(x):
            assert np.isnan(y)
        else:
            assert x == y, field


def test_round_trip_every_payload_type(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    src = payloads()
    assert {type(p) for p in src.values()} == {c.payload for c in m.CODECS}
    with mcap_io.Recorder(path) as rec:
        for i, (topic, p) in enumerate(src.items()):
            rec.write(topic, 1_000 + i, p)
    got = {topic: (t, p) for topic, t, p in mcap_io.read(path)}
    assert list(got) == list(src)  # log-time order = write order here
    for i, (topic, p) in enumerate(src.items()):
        assert got[topic][0] == 1_000 + i
        assert_payload_equal(p, got[topic][1])
    assert got["/probe/pose/refined"][1].valid is False  # type: ignore[attr-defined]


def test_schemas_carry_full_descriptor_sets_and_foxglove_names(tmp_path: Path) -> None:
    from google.protobuf import descriptor_pb2

    path = tmp_path / "s.mcap"
    with mcap_io.Recorder(path) as rec:
        for i, (topic, p) in enumerate(payloads().items()):
            rec.write(topic, i, p)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    names = {s.name for s in summary.schemas.values()}
    assert {
        "foxglove.RawImage",
        "foxglove.PoseInFrame",
        "foxglove.CameraCalibration",
        "foxglove.FrameTransform",
        "mlrecon.Calibration",
    } <= names
    for s in summary.schemas.values():
        assert s.encoding == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(s.data)
        files = [fd.name for fd in fds.file]
        # the message's own file is last, every dependency before it (PoseInFrame needs Pose, Time...)
        msg = s.name.split(".")[-1]
        assert any(msg in [mt.name for mt in fd.message_type] for fd in fds.file[-1:]), files
        for fd in fds.file:
            for dep in fd.dependency:
                assert dep in files[: files.index(fd.name)]
    assert all(c.message_encoding == "protobuf" for c in summary.channels.values())


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_mcap_library_reads_our_files_with_crcs(tmp_path: Path, compression: str) -> None:
    path = tmp_path / "lib.mcap"
    with mcap_io.Recorder(path, chunk_size=2000, compression=compression) as rec:
        for i in range(300):
            rec.write("/a", i * 1000, m.Scalar(float(i)))
            rec.write("/b", i * 1000 + 1, m.Text(str(i)))
        rec.add_metadata("info", {"k": "v"})
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        got = [(c.topic, msg.log_time) for _, c, msg in reader.iter_messages(log_time_order=True)]
        stats = reader.get_summary().statistics  # type: ignore[union-attr]
    assert len(got) == 600 and got[0] == ("/a", 0) and got[-1] == ("/b", 299_001)
    assert stats.message_count == 600 and stats.chunk_count > 1
    assert mcap_io.read_metadata(path) == {"info": {"k": "v"}}
    # integrity: zstd frames carry their XXH64 checksum (chunk CRC 0 = not computed), lz4 and plain chunks
    # the CRC32 of their records, which the library checks
    crcs = {(c.compression, c.uncompressed_crc != 0) for c in _chunks(path)}
    assert crcs == ({("zstd", False)} if compression == "zstd" else {(compression.replace("none", ""), True)})


def _chunks(path: Path) -> list[object]:
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        return [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_background_writer_gives_the_bytes_of_inline_writing(tmp_path: Path, compression: str) -> None:
    rng = np.random.default_rng(4)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(40)]

    def write(p: Path, background: bool) -> bytes:
        with mcap_io.Recorder(
            p, compression=compression, chunk_size=20_000, flush_interval_s=None, background=background
        ) as rec:
            for i, f in enumerate(frames):
                rec.write("/camera/color", i * 33_333_333, m.Image(f, "rgb8", "camera"))
                if i == 20:
                    rec.add_metadata("mid", {"i": str(i)})
                    rec.flush()
        return p.read_bytes()

    a, b = write(tmp_path / "bg.mcap", True), write(tmp_path / "inline.mcap", False)
    assert a == b and len(_chunks(tmp_path / "bg.mcap")) > 5
    assert mcap_io.read_metadata(tmp_path / "bg.mcap") == {"mid": {"i": "20"}}


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_identical_write_sequences_give_identical_bytes(tmp_path: Path, compression: str) -> None:
    def write(p: Path) -> bytes:
        with mcap_io.Recorder(p, compression=compression, chunk_size=5000, flush_interval_s=None) as rec:
            rec.add_metadata("run", {"seed": "3"})
            for i in range(200):
                rec.write("/us/image", i * 33_333_333, m.Image(np.full((8, 8), i % 256, np.uint8)))
                rec.write("/probe/pose/tracked", i * 33_333_333, m.Pose(np.eye(4)))
        return p.read_bytes()

    a, b = write(tmp_path / "a.mcap"), write(tmp_path / "b.mcap")
    assert a == b
    # ... and chunks were cut (by size and by the 1 s log-time span), not one chunk for everything
    assert McapSource(tmp_path / "a.mcap").report.chunks > 3


def test_log_time_span_closes_chunks_whatever_the_speed(tmp_path: Path) -> None:
    path = tmp_path / "span.mcap"
    with mcap_io.Recorder(path, flush_interval_s=None, chunk_span_s=1.0) as rec:
        for i in range(50):  # 5 s of log time, tiny messages: only the span can close chunks
            rec.write("/x", i * 100_000_000, m.Scalar(i))
    src = McapSource(path)
    assert len(src.chunks) == 5
    assert all(c.end_ns - c.start_ns < 1_000_000_000 for c in src.chunks)


def test_flush_within_a_second_puts_messages_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    rec = mcap_io.Recorder(path, flush_interval_s=0.5, chunk_span_s=None)
    try:
        for i in range(10):
            rec.write("/x", i, m.Scalar(i))
        # no further writes: only the background timer can close the chunk
        deadline = time.monotonic() + 3.0
        n = 0
        while time.monotonic() < deadline:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RecordingWarning)
                n = sum(1 for _ in mcap_io.read_raw(path))
            if n == 10:
                break
            time.sleep(0.1)
        assert n == 10, "the open chunk was not flushed by the timer"
        # a writer that keeps writing for > 1 s also leaves its messages on disk while still open
        t0 = time.monotonic()
        i = 10
        while time.monotonic() - t0 < 1.2:
            rec.write("/x", i, m.Scalar(i))
            i += 1
            time.sleep(0.01)
        rec.flush()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RecordingWarning)
            src = McapSource(path)
            assert sum(1 for _ in src.messages()) == i
            assert src.report.recovered and not src.report.summary
    finally:
        rec.close()
    assert McapSource(path).report.summary


def test_topic_filter_and_half_open_time_range(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    with mcap_io.Recorder(path, chunk_size=300) as rec:
        for i in range(100):
            rec.write("/a", i * 10, m.Scalar(i))
            rec.write("/b", i * 10 + 5, m.Scalar(-i))
    a = [(t, p.value) for _, t, p in mcap_io.read(path, topics=["/a"])]
    assert a == [(i * 10, float(i)) for i in range(100)]
    window = [(topic, t) for topic, t, _ in mcap_io.read(path, start_ns=200, end_ns=300)]
    assert window[0] == ("/a", 200) and window[-1] == ("/b", 295) and len(window) == 20
    assert list(mcap_io.read(path, topics=["/nothing"])) == []


def test_non_monotonic_and_repeated_times_read_in_stable_log_time_order(tmp_path: Path) -> None:
    path = tmp_path / "nm.mcap"
    times = [5, 3, 3, 9, 1, 7, 7, 2]
    with mcap_io.Recorder(path, chunk_size=150, flush_interval_s=None) as rec:
        for i, t in enumerate(times):
            rec.write("/x", t, m.Scalar(i))
    got = [(t, int(p.value)) for _, t, p in mcap_io.read(path)]
    expected = sorted(((t, i) for i, t in enumerate(times)), key=lambda x: x[0])  # stable: file order on ties
    assert got == expected
    src = McapSource(path)
    list(src.messages())
    # 3 (after 5), 3, 1, 7 (after 9), 7, 2: six messages earlier than an earlier one
    assert src.report.out_of_order == {"/x": 6}


def test_recorder_refuses_bad_use(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="compression"):
        mcap_io.Recorder(tmp_path / "x.mcap", compression="gzip")
    with pytest.raises(UserError, match="does not exist"):
        mcap_io.Recorder(tmp_path / "no" / "x.mcap")
    rec = mcap_io.Recorder(tmp_path / "y.mcap")
    rec.write("/a", 1, m.Scalar(1))
    with pytest.raises(ValueError, match="carries mlrecon.Scalar"):
        rec.write("/a", 2, m.Text("x"))
    with pytest.raises(ValueError, match="unknown"):
        rec.write_encoded("/c", 3, "ros.Foo", b"")
    with pytest.raises(ValueError, match="64-bit"):
        rec.write("/a", -1, m.Scalar(1))
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        rec.write("/a", 4, m.Scalar(1))
    assert [t for _, t, _ in mcap_io.read(tmp_path / "y.mcap")] == [1]


def test_write_encoded_passes_foreign_schemas_through(tmp_path: Path) -> None:
    path = tmp_path / "fw.mcap"
    with mcap_io.Recorder(path) as rec:
        rec.channel_id("/foreign", "acme.Thing", schema_data=b"\x0a\x00")
        rec.write_encoded("/foreign", 10, "acme.Thing", b"\x01\x02")
    assert list(mcap_io.read_raw(path)) == [("/foreign", "acme.Thing", 10, b"\x01\x02")]


def test_streaming_stream_target_and_dropped_recorder(tmp_path: Path) -> None:
    import gc

    buf = io.BytesIO()
    rec = mcap_io.Recorder(buf, flush_interval_s=None)
    rec.write("/a", 1, m.Scalar(1))
    rec.close()
    assert buf.getvalue().endswith(b"\x89MCAP0\r\n")
    path = tmp_path / "dropped.mcap"
    rec2 = mcap_io.Recorder(path)
    rec2.write("/a", 1, m.Scalar(1))
    del rec2
    gc.collect()
    assert McapSource(path).report.summary  # finalised on collection


class _FullDisk(io.BytesIO):
    """A stream that fails like a full disk once it holds ``limit`` bytes."""

    def __init__(self, limit: int) -> None:
        super().__init__()
        self.limit = limit

    def write(self, data: bytes) -> int:  # type: ignore[override]
        if self.tell() + len(data) > self.limit:
            raise OSError(28, "No space left on device")
        return super().write(data)


@pytest.mark.parametrize("background", [True, False])
def test_write_error_stops_the_recording_with_one_sentence_and_leaves_it_recoverable(
    tmp_path: Path, background: bool
) -> None:
    stream = _FullDisk(20_000)
    rec = mcap_io.Recorder(stream, chunk_size=2_000, flush_interval_s=None, background=background)
    with pytest.raises(mcap_io.RecordingError, match="No space left on device") as e:
        for i in range(10_000):
            rec.write("/x", i, m.Image(np.full((16, 16), i % 256, np.uint8)))
    assert "\n" not in str(e.value) and isinstance(e.value, UserError)
    with pytest.raises(mcap_io.RecordingError):
        rec.write("/x", 0, m.Scalar(1))
    rec.close()  # no second error
    path = tmp_path / "full.mcap"
    path.write_bytes(stream.getvalue())
    got = quiet_read_all(path)
    assert 0 < len(got) < 10_000
    assert [t for _, t, _ in got] == list(range(len(got)))
    with pytest.raises(UserError, match="cannot create the recording"):
        mcap_io.Recorder(tmp_path)  # a folder


def test_write_error_in_the_last_chunk_is_raised_by_close() -> None:
    rec = mcap_io.Recorder(_FullDisk(3_000), flush_interval_s=None)
    noise = np.random.default_rng(0).integers(0, 256, (64, 64), dtype=np.uint8)
    rec.write("/x", 0, m.Image(noise))  # 4 kB that do not compress: stays in the open chunk
    with pytest.raises(mcap_io.RecordingError, match="No space left on device"):
        rec.close()
    rec.close()  # said once


def quiet_read_all(path: Path) -> list[tuple[str, int, object]]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        return list(mcap_io.read(path))


def test_concurrent_writers_and_the_flush_timer_lose_nothing(tmp_path: Path) -> None:
    import threading

    path = tmp_path / "threads.mcap"
    rec = mcap_io.Recorder(path, flush_interval_s=0.05, chunk_size=3000)

    def writer(k: int) -> None:
        for i in range(300):
            rec.write(f"/w{k}", i * 1000 + k, m.Scalar(i))

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    got: dict[str, list[float]] = {}
    for topic, _, p in mcap_io.read(path):
        got.setdefault(topic, []).append(p.value)  # type: ignore[attr-defined]
    assert got == {f"/w{k}": [float(i) for i in range(300)] for k in range(4)}
    with open(path, "rb") as f:
        seqs = [msg.sequence for _, _ch, msg in make_reader(f).iter_messages(topics=["/w0"])]
    assert seqs == list(range(300))


def test_read_ahead_gives_the_library_order_and_stops_with_the_reader(tmp_path: Path) -> None:
    import threading

    path = tmp_path / "ahead.mcap"
    rng = np.random.default_rng(2)
    with mcap_io.Recorder(path, chunk_size=10_000, flush_interval_s=None) as rec:
        for i in range(120):
            rec.write("/us/image", (i * 7919) % 120 * 1000, m.Image(rng.integers(0, 256, (32, 64), np.uint8)))
            rec.write("/x", i * 1000 + 1, m.Scalar(i))
    assert McapSource(path).report.chunks > 20
    with open(path, "rb") as f:
        want = [
            (c.topic, msg.log_time, msg.data)
            for _, c, msg in make_reader(f).iter_messages(log_time_order=True)
        ]
    got = [(topic, t, data) for topic, _, t, data in mcap_io.read_raw(path)]
    assert sorted(got, key=lambda g: g[1]) == sorted(want, key=lambda w: w[1]) and len(got) == 240
    assert [g[1] for g in got] == sorted(g[1] for g in got)
    it = mcap_io.read_raw(path)
    for _ in range(3):
        next(it)
    assert any(th.name.startswith("mcap-read") for th in threading.enumerate())
    it.close()  # type: ignore[attr-defined]
    assert not any(th.name.startswith("mcap-read") for th in threading.enumerate())


def test_a_stream_that_fails_at_once_leaves_no_writer_thread() -> None:
    import threading

    before = sum(th.name == "mcap-writer" for th in threading.enumerate())
    with pytest.raises(mcap_io.RecordingError, match="No space left on device"):
        mcap_io.Recorder(_FullDisk(4))
    assert sum(th.name == "mcap-writer" for th in threading.enumerate()) == before
