"""MCAP recording and replay of typed payloads (see :mod:`mlrecon.runtime.messages`).

:class:`Recorder` writes payloads with protobuf schemas (Foxglove's where they exist, each with its full
``FileDescriptorSet``) into zstd or lz4 chunks. A chunk closes when it reaches ``chunk_size`` bytes, when
its log-time span reaches ``chunk_span_s``, and (unless disabled) when it has been open for
``flush_interval_s`` of wall time; a background timer does the last even when no message arrives, so a
crash (SIGKILL, power cut of the process) loses at most about that much. Schema and channel records are
written outside chunks, ahead of the chunk that first uses them, so a damaged chunk never hides a channel.
No wall-clock value is written: publish_time = log_time, and with ``flush_interval_s=None`` the chunk
boundaries depend only on the written sequence, so identical write sequences give identical bytes.

:func:`read` / :func:`read_raw` stream messages in log-time order without loading the file, through
:class:`mlrecon.io.mcap_recover.McapSource`: files without a summary (a killed writer) are recovered by a
scan, damaged chunks are skipped with a :class:`~mlrecon.io.mcap_recover.RecordingWarning`.
"""

from __future__ import annotations

import atexit
import os
import queue
import struct
import sys
import threading
import time
import weakref
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import lz4.frame
import zstandard
from google.protobuf import descriptor_pb2
from mcap.data_stream import RecordBuilder
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.well_known import MessageEncoding, SchemaEncoding

from mlrecon.errors import UserError
from mlrecon.io.mcap_recover import MAGIC, McapSource, ReadReport, RecordingWarning
from mlrecon.runtime import messages

__all__ = [
    "McapSource",
    "Recorder",
    "ReadReport",
    "RecordingError",
    "RecordingWarning",
    "file_descriptor_set",
    "open_recording",
    "read",
    "read_metadata",
    "read_raw",
]

_COMPRESSION = ("zstd", "lz4", "none")
#: zstd level of recordings: the first of zstd's fast (negative) levels, see :class:`Recorder`.
DEFAULT_ZSTD_LEVEL = -1


class RecordingError(UserError):
    """Writing a recording failed (disk full, device gone); one sentence naming the file."""


_OP_MESSAGE = 0x05
_MSG_RECORD = struct.Struct("<BQHIQQ")


def file_descriptor_set(proto_cls: Any) -> bytes:
    """Serialized FileDescriptorSet of a message class and every file it depends on (dependencies first)."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fdp = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(fdp)
        fds.file.append(fdp)

    add(proto_cls.DESCRIPTOR.file)
    return fds.SerializeToString(deterministic=True)


_file_descriptor_set = file_descriptor_set  # the scaffold's private name


class _OpenChunk:
    """Message records of the chunk being filled, with their per-channel message index."""

    __slots__ = ("parts", "size", "start_ns", "end_ns", "count", "index", "opened_at")

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.start_ns = 0
        self.end_ns = 0
        self.count = 0
        self.index: dict[int, list[tuple[int, int]]] = {}
        self.opened_at = 0.0

    def add(self, channel_id: int, seq: int, log_time: int, data: bytes) -> None:
        if self.count == 0:
            self.start_ns = self.end_ns = log_time
            self.opened_at = time.monotonic()
        else:
            self.start_ns = min(self.start_ns, log_time)
            self.end_ns = max(self.end_ns, log_time)
        self.index.setdefault(channel_id, []).append((log_time, self.size))
        head = _MSG_RECORD.pack(_OP_MESSAGE, 22 + len(data), channel_id, seq & 0xFFFFFFFF, log_time, log_time)
        self.parts.append(head)
        self.parts.append(data)
        self.size += len(head) + len(data)
        self.count += 1


class _ByteSink:
    """The output stream and all that depends on byte order: offsets, chunk and metadata indexes.

    Jobs (raw records, chunks to compress, flush barriers) are done strictly in submission order, on a
    background thread ("mcap-writer") when ``background`` is true, else inline. zstd, lz4, ``zlib.crc32``
    and file writes release the GIL, so in the background a chunk is compressed on another core while
    the caller decodes and schedules the next messages. The queue holds at most ``depth`` jobs, which
    bounds both memory and how long a closed chunk waits before it reaches the OS.

    A write error does not raise here: it is kept in :attr:`error` (the first one) and every later job
    is dropped; the :class:`Recorder` turns it into one :class:`RecordingError`.

    The thread holds this object, never the Recorder, so a dropped Recorder can still be collected.
    """

    def __init__(
        self,
        stream: IO[bytes],
        own: bool,
        compression: str,
        level: int,
        fsync: bool,
        background: bool,
        depth: int = 2,
    ) -> None:
        self.stream = stream
        self.own = own
        self.compression = compression
        self.zstd = (
            zstandard.ZstdCompressor(level=level, write_checksum=True) if compression == "zstd" else None
        )
        self.fsync = fsync
        self.pos = 0  # bytes written so far (offsets for the indexes)
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.error: OSError | None = None
        self._queue: queue.Queue[Any] | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=max(1, depth))
            self._thread = threading.Thread(target=self._work, name="mcap-writer", daemon=True)
            self._thread.start()

    # -- submission (caller side) -------------------------------------------------------------------------
    def put(self, job: Any) -> None:
        """Queue one job: ``bytes`` (records written as they are), ``_OpenChunk``, ``_Meta`` or ``_Push``."""
        if self._queue is None:
            self._do(job)
        else:
            self._queue.put(job)

    def push(self) -> None:
        """Wait until every job so far is written and the stream flushed (fsynced with ``fsync``)."""
        done = threading.Event()
        self.put(_Push(done))
        done.wait()

    def stop(self) -> None:
        """Finish the queued jobs and end the thread; later jobs run inline (the summary, at close)."""
        th, q = self._thread, self._queue
        self._thread = self._queue = None
        if th is None or q is None:
            return
        if th.is_alive() and not sys.is_finalizing():
            q.put(_STOP)
            th.join()
        while True:  # a thread that cannot run any more (interpreter shutdown): do what it left inline
            try:
                job = q.get_nowait()
            except queue.Empty:
                break
            if job is not _STOP:
                self._do(job)

    # -- the writer ---------------------------------------------------------------------------------------
    def _work(self) -> None:
        q = self._queue
        assert q is not None
        while True:
            job = q.get()
            if job is _STOP:
                return
            self._do(job)

    def _do(self, job: Any) -> None:
        if isinstance(job, _Push):
            if self.error is None:
                try:
                    self._flush()
                except OSError as e:
                    self._failed(e)
            job.done.set()
            return
        if self.error is not None:
            return  # stopped: drop whatever comes after the failure
        try:
            if isinstance(job, _OpenChunk):
                self._write_chunk(job)
                self._flush()
            elif isinstance(job, _Meta):
                self.metadata_indexes.append(
                    MetadataIndex(offset=self.pos, length=len(job.raw), name=job.name)
                )
                self._emit(job.raw)
            else:
                self._emit(job)
        except OSError as e:
            self._failed(e)

    def _failed(self, e: OSError) -> None:
        self.error = e
        if self.own:
            try:
                self.stream.close()
            except OSError:
                pass

    def _emit(self, data: bytes | memoryview) -> None:
        self.stream.write(data)
        self.pos += len(data)

    def _flush(self) -> None:
        self.stream.flush()
        if self.fsync and hasattr(self.stream, "fileno"):
            os.fsync(self.stream.fileno())

    def _write_chunk(self, c: _OpenChunk) -> None:
        # Compress part by part: no joined copy of the chunk is ever made. zstd frames carry their own
        # XXH64 content checksum, checked by every zstd decoder: the chunk CRC is then 0 ("not computed",
        # MCAP spec), which saves a CRC32 pass. lz4 and uncompressed chunks carry the CRC32 (faster than
        # lz4's XXH32 frame checksum, and what MCAP readers check).
        usize = c.size
        crc = 0
        if self.compression == "zstd":
            assert self.zstd is not None
            cobj = self.zstd.compressobj(size=usize)
            payload = [cobj.compress(part) for part in c.parts]
            payload.append(cobj.flush())
            comp_name = "zstd"
        else:
            for part in c.parts:
                crc = zlib.crc32(part, crc)
            if self.compression == "lz4":
                lzc = lz4.frame.LZ4FrameCompressor()
                payload = [lzc.begin(usize)] + [lzc.compress(part) for part in c.parts] + [lzc.flush()]
                comp_name = "lz4"
            else:
                payload, comp_name = c.parts, ""
        psize = sum(len(p) for p in payload)
        # The chunk record written field by field (the bytes of mcap.records.Chunk.write).
        comp = comp_name.encode()
        length = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + psize
        head = struct.pack("<BQQQQI", 0x06, length, c.start_ns, c.end_ns, usize, crc)
        head += struct.pack("<I", len(comp)) + comp + struct.pack("<Q", psize)
        chunk_offset = self.pos
        self._emit(head)
        for piece in payload:
            if piece:
                self._emit(piece)
        chunk_length = len(head) + psize
        index_start = self.pos
        offsets: dict[int, int] = {}
        rb = RecordBuilder()
        for cid in sorted(c.index):
            offsets[cid] = index_start + rb.count
            MessageIndex(channel_id=cid, records=c.index[cid]).write(rb)
        index_bytes = rb.end()
        self._emit(index_bytes)
        self.chunk_indexes.append(
            ChunkIndex(
                message_start_time=c.start_ns,
                message_end_time=c.end_ns,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=len(index_bytes),
                compression=comp_name,
                compressed_size=psize,
                uncompressed_size=usize,
            )
        )


class _Meta:
    """A metadata record to write (its index entry needs the offset it lands at)."""

    __slots__ = ("name", "raw")

    def __init__(self, name: str, raw: bytes) -> None:
        self.name = name
        self.raw = raw


class _Push:
    """A barrier: flush the stream once everything before it is written, then set ``done``."""

    __slots__ = ("done",)

    def __init__(self, done: threading.Event) -> None:
        self.done = done


_STOP = object()


class Recorder:
    """Write typed payloads to an MCAP file.

    Parameters
    ----------
    path : path or binary file
        Output file (created or truncated) or an open binary stream.
    compression : {"zstd", "lz4", "none"}
    chunk_size : int
        A chunk closes once it holds this many uncompressed bytes.
    flush_interval_s : float or None
        Upper bound on the wall time a written message stays only in memory; a background timer closes an
        older open chunk. ``None`` disables wall-clock flushing (then the bytes depend only on the writes).
    chunk_span_s : float or None
        A chunk also closes when a message's log time is this far past the chunk's first one, so replays at
        any speed cut identical chunks.
    profile : str
        MCAP profile string written in the header.
    level : int
        zstd compression level, default :data:`DEFAULT_ZSTD_LEVEL` (-1; ``zstd -1`` ... ``-5`` are the fast
        levels, 1 ... 19 the stronger ones). -1 gives within a few percent of level 1's size on RGB-D
        frames and skips entropy coding of what does not compress (sensor noise), which makes noisy frames
        3x faster to write and 8x faster to read (docs/runtime.md, Performance).
    fsync : bool
        Also ``os.fsync`` after each chunk (survives an OS crash, costs a disk round trip per chunk).
    background : bool
        Compress and write closed chunks on a background thread (at most two queued), overlapping the
        caller's work; ``False`` does it inline in the call that closes the chunk. The bytes are the same.

    Notes
    -----
    Thread-safe: every method takes one lock, which the flush timer also takes. With ``background`` a
    write error (disk full) is raised by the next call after it happened, by :meth:`flush` or by
    :meth:`close`; the file keeps every chunk written before it.
    """

    def __init__(
        self,
        path: str | Path | IO[bytes],
        *,
        compression: str = "zstd",
        chunk_size: int = 4 * 1024 * 1024,
        flush_interval_s: float | None = 1.0,
        chunk_span_s: float | None = 1.0,
        profile: str = "",
        level: int = DEFAULT_ZSTD_LEVEL,
        fsync: bool = False,
        background: bool = True,
    ) -> None:
        if compression not in _COMPRESSION:
            raise UserError(f"compression {compression!r} is not one of {', '.join(_COMPRESSION)}")
        self._broken = ""
        self._closed = False
        self._stop = threading.Event()
        self._timer: threading.Thread | None = None
        own = not hasattr(path, "write")
        if own:
            target = Path(path)  # type: ignore[arg-type]
            if not target.parent.is_dir():
                raise UserError(f"{target}: folder {target.parent} does not exist")
            self.path: Path | None = target
            try:
                stream: IO[bytes] = open(target, "wb")  # noqa: SIM115 (closed by the sink)
            except OSError as e:
                raise UserError(f"{target}: cannot create the recording ({e.strerror or e})") from None
        else:
            self.path = None
            stream = path  # type: ignore[assignment]
        self._compression = compression
        self._chunk_size = int(chunk_size)
        self._span_ns = None if chunk_span_s is None else int(chunk_span_s * 1e9)
        self._flush_interval = flush_interval_s
        self._lock = threading.RLock()
        self._schemas: dict[str, int] = {}
        self._schema_records: list[Schema] = []
        self._channels: dict[str, tuple[int, str]] = {}
        self._channel_records: list[Channel] = []
        self._seq: dict[str, int] = {}
        self._counts: dict[int, int] = {}
        self._chunk = _OpenChunk()
        self._message_count = 0
        self._start_ns: int | None = None
        self._end_ns = 0
        rb = RecordBuilder()
        Header(profile=profile, library="mlrecon").write(rb)
        self._sink = _ByteSink(stream, own, compression, level, fsync, background)
        self._sink.put(MAGIC + rb.end())
        self._sink.push()
        if self._sink.error is not None:
            self._sink.stop()
            self._raise_if_failed()
        if flush_interval_s is not None and flush_interval_s > 0:
            self._timer = threading.Thread(
                target=_flush_loop,
                args=(weakref.ref(self), self._stop, flush_interval_s),
                name="mcap-flush",
                daemon=True,
            )
            self._timer.start()
        _OPEN.add(self)

    # -----------------------------------------------------------------------------------------------------
    def _raise_if_failed(self) -> None:
        """Turn the sink's first write error into one RecordingError (raised once; later calls re-raise)."""
        e = self._sink.error
        if e is None or self._broken:
            return
        where = self.path or "the output stream"
        self._broken = (
            f"{where}: recording stopped, writing failed ({e.strerror or e}); the file keeps every "
            "chunk completed before the error and is read by a recovery scan"
        )
        self._closed = True
        self._stop.set()
        raise RecordingError(self._broken) from None

    def _tick(self) -> bool:
        """Close the open chunk if it is older than the flush interval; False once closed."""
        with self._lock:
            if self._closed:
                return False
            c = self._chunk
            if (
                c.count
                and self._flush_interval is not None
                and time.monotonic() - c.opened_at >= self._flush_interval
            ):
                self._finish_chunk()
            return True

    def _check_open(self) -> None:
        self._raise_if_failed()
        if self._broken:
            raise RecordingError(self._broken)
        if self._closed:
            raise ValueError("this Recorder is closed")

    def channel_id(self, topic: str, schema_name: str, schema_data: bytes | None = None) -> int:
        """Register ``topic`` with ``schema_name`` (idempotent); a topic keeps one schema for good.

        ``schema_data`` (a serialized FileDescriptorSet) is needed only for schemas that
        :mod:`mlrecon.runtime.messages` does not know, such as a foreign recording's on pass-through.
        """
        with self._lock:
            self._check_open()
            if topic in self._channels:
                cid, existing = self._channels[topic]
                if existing != schema_name:
                    raise ValueError(f"channel {topic} carries {existing}, cannot write {schema_name}")
                return cid
            if schema_name not in self._schemas:
                if schema_data is None:
                    codec = messages.BY_SCHEMA.get(schema_name)
                    if codec is None:
                        raise ValueError(f"schema {schema_name!r} is unknown and no schema data was given")
                    schema_data = file_descriptor_set(codec.proto)
                sid = len(self._schema_records) + 1
                schema = Schema(id=sid, name=schema_name, encoding=SchemaEncoding.Protobuf, data=schema_data)
                self._schema_records.append(schema)
                self._schemas[schema_name] = sid
                rb = RecordBuilder()
                schema.write(rb)
                self._sink.put(rb.end())
            cid = len(self._channel_records) + 1
            channel = Channel(
                id=cid,
                topic=topic,
                message_encoding=MessageEncoding.Protobuf,
                schema_id=self._schemas[schema_name],
                metadata={},
            )
            self._channel_records.append(channel)
            rb = RecordBuilder()
            channel.write(rb)
            # queued ahead of the chunk that first uses it: a damaged chunk never hides a channel
            self._sink.put(rb.end())
            self._raise_if_failed()
            self._channels[topic] = (cid, schema_name)
            self._seq[topic] = 0
            self._counts[cid] = 0
            return cid

    def write(self, topic: str, log_time_ns: int, payload: Any) -> None:
        """Encode and write one payload on ``topic`` at ``log_time_ns`` (nanoseconds)."""
        schema_name, data, _ = messages.encode(payload, log_time_ns)
        self.write_encoded(topic, log_time_ns, schema_name, data)

    def write_encoded(self, topic: str, log_time_ns: int, schema_name: str, data: bytes) -> None:
        """Write already-encoded bytes (the pass-through path of replay)."""
        t = int(log_time_ns)
        if not 0 <= t < 1 << 64:
            raise ValueError(f"log time {t} ns on {topic} is outside the unsigned 64-bit range")
        with self._lock:
            cid = self.channel_id(topic, schema_name)
            c = self._chunk
            if (
                c.count
                and self._span_ns is not None
                and (t - c.start_ns >= self._span_ns or c.end_ns - t >= self._span_ns)
            ):
                self._finish_chunk()
                c = self._chunk
            seq = self._seq[topic]
            self._seq[topic] = seq + 1
            c.add(cid, seq, t, bytes(data))
            self._counts[cid] += 1
            self._message_count += 1
            self._start_ns = t if self._start_ns is None else min(self._start_ns, t)
            self._end_ns = max(self._end_ns, t)
            if c.size >= self._chunk_size or (
                self._flush_interval is not None and time.monotonic() - c.opened_at >= self._flush_interval
            ):
                self._finish_chunk()

    def _finish_chunk(self) -> None:
        """Hand the open chunk to the sink (compressed and written there) and open a new one."""
        c = self._chunk
        if c.count == 0:
            return
        self._chunk = _OpenChunk()
        self._sink.put(c)
        self._raise_if_failed()

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (what a crash after this point cannot lose)."""
        with self._lock:
            if self._closed:
                return
            self._finish_chunk()
            self._sink.push()
            self._raise_if_failed()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record (string keys and values) now, outside any chunk."""
        with self._lock:
            self._check_open()
            rb = RecordBuilder()
            Metadata(name=name, metadata={str(k): str(v) for k, v in data.items()}).write(rb)
            self._sink.put(_Meta(name, rb.end()))
            self._raise_if_failed()

    def close(self) -> None:
        """Write the last chunk, the summary (schemas, channels, statistics, indexes) and the footer.

        Raises
        ------
        RecordingError
            If writing failed and no earlier call has said so.
        """
        with self._lock:
            _OPEN.discard(self)
            if self._closed:
                self._sink.stop()
                return
            self._stop.set()
            if self._chunk.count:
                c, self._chunk = self._chunk, _OpenChunk()
                self._sink.put(c)
            self._sink.stop()  # every chunk written: the indexes and offsets are final
            self._closed = True
            sink = self._sink
            if sink.error is None:
                sink.put(self._summary_bytes())
                sink.put(_Push(threading.Event()))
            if sink.own and sink.error is None:
                try:
                    sink.stream.close()
                except OSError as e:
                    sink._failed(e)
            self._raise_if_failed()
        if self._timer is not None and self._timer is not threading.current_thread():
            self._timer.join(timeout=1.0)

    def _summary_bytes(self) -> bytes:
        """Data end, summary section (schemas, channels, statistics, indexes, offsets), footer and magic."""
        sink = self._sink
        rb = RecordBuilder()
        DataEnd(data_section_crc=0).write(rb)
        data_end = rb.end()
        summary_start = sink.pos + len(data_end)
        srb = RecordBuilder()
        groups: list[tuple[int, int, int]] = []

        def group(opcode: int, records: Iterable[Any]) -> None:
            start = srb.count
            for r in records:
                r.write(srb)
            groups.append((opcode, summary_start + start, srb.count - start))

        group(0x03, self._schema_records)
        group(0x04, self._channel_records)
        stats = Statistics(
            message_count=self._message_count,
            schema_count=len(self._schema_records),
            channel_count=len(self._channel_records),
            attachment_count=0,
            metadata_count=len(sink.metadata_indexes),
            chunk_count=len(sink.chunk_indexes),
            message_start_time=self._start_ns or 0,
            message_end_time=self._end_ns,
            channel_message_counts=dict(self._counts),
        )
        group(0x0B, [stats])
        group(0x08, sink.chunk_indexes)
        group(0x0D, sink.metadata_indexes)
        offsets_start = summary_start + srb.count
        for opcode, start, length in groups:
            SummaryOffset(group_opcode=opcode, group_start=start, group_length=length).write(srb)
        summary = srb.end()
        crc = zlib.crc32(struct.pack("<BQQQ", 0x02, 20, summary_start, offsets_start), zlib.crc32(summary))
        frb = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc).write(frb)
        return data_end + summary + frb.end() + MAGIC

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # A Recorder dropped without close() still leaves a complete file.
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass


#: Recorders not yet closed: closed at interpreter exit while their writer threads can still run.
_OPEN: weakref.WeakSet[Recorder] = weakref.WeakSet()


@atexit.register
def _close_open_recorders() -> None:
    for rec in list(_OPEN):
        try:
            rec.close()
        except Exception:  # noqa: BLE001 - exit goes on; the file is still recoverable by a scan
            pass


def _flush_loop(ref: weakref.ref[Recorder], stop: threading.Event, interval: float) -> None:
    """Body of the flush timer; holds the Recorder only weakly so a dropped Recorder can be collected.

    A write error here stops the timer; the Recorder keeps the message and raises it on the next call.
    """
    tick = max(0.01, interval / 4)
    while not stop.wait(tick):
        rec = ref()
        try:
            if rec is None or not rec._tick():
                return
        except RecordingError:
            return
        del rec


# ---------------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------------


def open_recording(path: str | Path, *, validate_crcs: bool = True) -> McapSource:
    """Open a recording for streaming reads; :attr:`McapSource.report` tells what was found or skipped."""
    return McapSource(path, validate_crcs=validate_crcs)


def read_raw(
    path: str | Path | McapSource,
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[tuple[str, str, int, bytes]]:
    """Stream (topic, schema name, log_time_ns, bytes) in log-time order (ties keep file order).

    Parameters
    ----------
    path : path or McapSource
        The recording (or an already opened source, whose report then collects what was skipped).
    topics : iterable of str, optional
        Only these channels.
    start_ns, end_ns : int, optional
        Half-open log-time window ``[start_ns, end_ns)``, nanoseconds.
    """
    src = path if isinstance(path, McapSource) else McapSource(path)
    for ch, t, data in src.messages(topics, start_ns, end_ns):
        yield ch.topic, ch.schema_name, t, data
    warn_skipped(src)


def warn_skipped(src: McapSource) -> None:
    """After a full pass over an indexed file: one closing warning with the totals of what was skipped."""
    r = src.report
    if (r.bad_chunks, r.skipped_records) != src.damage_at_open or r.suppressed_warnings:
        lost = "an unknown number of" if r.skipped_messages < 0 else str(r.skipped_messages)
        r.warn(
            f"{src.path}: {r.bad_chunks} damaged chunks ({lost} messages) and {r.skipped_records} "
            "damaged records were skipped"
        )


def read(
    path: str | Path | McapSource,
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    *,
    strict: bool = False,
) -> Iterator[tuple[str, int, Any]]:
    """Stream decoded (topic, log_time_ns, payload) in log-time order.

    A message that does not decode (:class:`messages.DecodeError`: bad bytes or an unknown schema) is
    counted in the source's report and skipped, with one :class:`RecordingWarning` at the end; with
    ``strict=True`` it raises a :class:`UserError` naming the file, channel and log time instead.
    """
    src = path if isinstance(path, McapSource) else McapSource(path)
    bad: dict[str, tuple[int, str]] = {}
    for topic, schema, t, data in read_raw(src, topics, start_ns, end_ns):
        try:
            payload = messages.decode(schema, data)
        except messages.DecodeError as e:
            if strict:
                raise UserError(f"{src.path}: message on {topic} at log time {t} ns: {e}") from None
            n, first = bad.get(topic, (0, str(e)))
            bad[topic] = (n + 1, first)
            src.report.decode_errors += 1
            continue
        yield topic, t, payload
    for topic, (n, first) in bad.items():
        src.report.warn(f"{src.path}: {n} messages on {topic} did not decode and were skipped ({first})")


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """All metadata records of a recording, by name."""
    return McapSource(path).read_metadata()
