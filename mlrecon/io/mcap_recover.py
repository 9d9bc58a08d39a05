"""A streaming, damage-tolerant MCAP reader.

:class:`McapSource` opens a file in one of two ways:

* **indexed**: the file ends with a readable footer and summary (schemas, channels, chunk indexes); chunks
  are read on demand through the chunk indexes.
* **recovered**: there is no readable summary (the writer was killed, the file was truncated, the summary is
  corrupt). The data section is scanned once from the start, record by record: every complete chunk is
  indexed, schemas/channels/metadata are collected, and the scan stops at the first incomplete record (the
  lost tail). A mangled record in the middle is skipped by searching forward for the next well-formed
  chunk. Files from other writers (which may declare channels inside chunks) have each chunk decompressed
  and checked during the scan; files of our own :class:`~mlrecon.io.mcap_io.Recorder` (channels outside
  chunks, message indexes after each chunk) are indexed from the chunk headers and message indexes, and
  each chunk is checked when it is read.

Either way :meth:`McapSource.messages` merges the chunks in log-time order (stable: ties keep file order)
holding only chunks whose time ranges overlap in memory, so memory stays flat over any file length.
Every record is bounds-checked against the file size before anything is allocated, so damaged input ends
in a warning or a :class:`~mlrecon.errors.UserError`, never in a ``MemoryError`` or a hang. What was
skipped is counted in :attr:`McapSource.report` and announced with :class:`RecordingWarning`.
"""

from __future__ import annotations

import array
import bisect
import collections
import concurrent.futures
import dataclasses
import heapq
import struct
import warnings
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import lz4.frame
import zstandard

from mlrecon.errors import UserError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0B, 0x0C, 0x0D, 0x0E, 0x0F
FOOTER_RECORD_SIZE = 1 + 8 + 20
MAX_DETAIL_WARNINGS = 10

_REC_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")
_CHUNK_FIXED = struct.Struct("<QQQI")
_COMPRESSIONS = ("", "zstd", "lz4")
_SCAN_BLOCK = 1 << 20
_DECOMPRESS_PIECE = 16 << 20
_RUN_BYTES = 8 << 20


class RecordingWarning(UserWarning):
    """Something in a recording was skipped or lost; the message says what and how much."""


class Corrupt(ValueError):
    """A record does not parse (one sentence)."""


# ---------------------------------------------------------------------------------------------------------
# Bounds-checked parsing of record contents
# ---------------------------------------------------------------------------------------------------------


class _Cursor:
    """Sequential little-endian reader over a bytes-like object that raises :class:`Corrupt` past its end."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: bytes | memoryview, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > self.end:
            raise Corrupt(f"field of {n} bytes runs past the end of its record")
        out = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return out

    def u16(self) -> int:
        return int.from_bytes(self.take(2), "little")

    def u32(self) -> int:
        return int.from_bytes(self.take(4), "little")

    def u64(self) -> int:
        return int.from_bytes(self.take(8), "little")

    def string(self) -> str:
        try:
            return self.take(self.u32()).decode("utf-8")
        except UnicodeDecodeError:
            raise Corrupt("string field is not UTF-8") from None

    def blob4(self) -> bytes:
        return self.take(self.u32())

    def string_map(self) -> dict[str, str]:
        n = self.u32()
        sub = _Cursor(self.buf, self.pos, self.pos + n)
        if sub.end > self.end:
            raise Corrupt("map runs past the end of its record")
        out: dict[str, str] = {}
        while sub.pos < sub.end:
            k = sub.string()
            out[k] = sub.string()
        self.pos = sub.end
        return out

    def id_map(self) -> dict[int, int]:
        n = self.u32()
        if n % 10 or self.pos + n > self.end:
            raise Corrupt("channel map has a bad length")
        out: dict[int, int] = {}
        for _ in range(n // 10):
            k = self.u16()
            out[k] = self.u64()
        return out


@dataclasses.dataclass(frozen=True)
class ChannelInfo:
    """A channel and its schema as declared in the file."""

    id: int
    topic: str
    message_encoding: str
    schema_id: int
    schema_name: str = ""
    schema_encoding: str = ""


@dataclasses.dataclass
class _Schema:
    id: int
    name: str
    encoding: str


@dataclasses.dataclass
class ChunkRef:
    """Where a run of messages lives: a chunk record, or a run of top-level (unchunked) message records."""

    order: int  # position in the file, for stable ordering
    offset: int  # offset of the chunk record (opcode byte), or of the first top-level message record
    length: int  # whole record length incl. the 9-byte record header, or the byte span of the run
    start_ns: int
    end_ns: int
    chunked: bool = True
    channel_ids: frozenset[int] | None = None  # from the chunk index, where known
    message_index_offsets: dict[int, int] | None = None
    verified: bool = False  # already decompressed and CRC-checked during a recovery scan
    messages: int = -1  # message count where known


@dataclasses.dataclass
class ReadReport:
    """What reading a recording found: index state, damage and what was skipped.

    Attributes
    ----------
    summary : bool
        The file had a readable summary section (it was closed properly).
    recovered : bool
        The data section was scanned without a summary (crash recovery).
    chunks, bad_chunks : int
        Chunks found / chunks that failed bounds, decompression or CRC checks and were skipped.
    skipped_messages : int
        Messages known to be lost with bad chunks (from message indexes; -1 where a count was unknowable).
    skipped_records : int
        Other records (schemas, channels, messages of undeclared channels, damaged spans) skipped.
    tail_lost_bytes : int
        Bytes after the last complete record that were not readable (truncation or a crash).
    decode_errors : int
        Messages whose payload did not decode to their schema (counted by :func:`mlrecon.io.mcap_io.read`).
    out_of_order : dict
        Per topic, messages whose log time is earlier than an earlier message's on that topic in file order.
    warnings : list of str
    """

    path: str
    summary: bool = False
    recovered: bool = False
    chunks: int = 0
    bad_chunks: int = 0
    skipped_messages: int = 0
    skipped_records: int = 0
    tail_lost_bytes: int = 0
    decode_errors: int = 0
    out_of_order: dict[str, int] = dataclasses.field(default_factory=dict)
    warnings: list[str] = dataclasses.field(default_factory=list)
    detail_warnings: int = 0
    suppressed_warnings: int = 0

    def warn(self, text: str, *, detail: bool = False) -> None:
        """Record and emit one :class:`RecordingWarning`.

        ``detail`` warnings (one per damaged chunk or span) stop after :data:`MAX_DETAIL_WARNINGS`; the
        rest are only counted, and the totals are always given by the closing summary warning.
        """
        if detail:
            if self.detail_warnings >= MAX_DETAIL_WARNINGS:
                self.suppressed_warnings += 1
                return
            self.detail_warnings += 1
        self.warnings.append(text)
        warnings.warn(text, RecordingWarning, stacklevel=3)


def _decompress(compression: str, data: bytes | memoryview, size: int, limit: int) -> bytes:
    """Decompress one chunk's records into exactly ``size`` bytes (raises Corrupt otherwise).

    Output is produced in pieces of at most 16 MiB, so a damaged size field or a damaged stream can never
    make this allocate more than the data really holds (plus one piece).
    """
    if size > limit:
        raise Corrupt(f"chunk declares {size} uncompressed bytes, over the {limit}-byte limit")
    if compression == "":
        if len(data) != size:
            raise Corrupt(f"uncompressed chunk holds {len(data)} bytes, declares {size}")
        return bytes(data)
    pieces: list[bytes] = []
    got = 0
    try:
        if compression == "zstd":
            with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as r:
                while got <= size:
                    piece = r.read(min(_DECOMPRESS_PIECE, size + 1 - got))
                    if not piece:
                        break
                    pieces.append(piece)
                    got += len(piece)
        elif compression == "lz4" and _lz4_content_size(data) == size and size <= 256 * len(data) + (1 << 20):
            # The frame states the same size and lz4 cannot expand more than ~255x: one shot is safe, and
            # several times faster than the bounded incremental path below.
            pieces.append(lz4.frame.decompress(data))
            got = len(pieces[0])
        elif compression == "lz4":
            d = lz4.frame.LZ4FrameDecompressor()
            # lz4 is ~10x slower when max_length is within a few kB of the output size: ask for twice as much
            step = min(_DECOMPRESS_PIECE, 2 * size + 65536)
            piece = d.decompress(data, max_length=step)
            while piece:
                pieces.append(piece)
                got += len(piece)
                if d.eof or got > size:
                    break
                piece = d.decompress(b"", max_length=step)
        else:
            raise Corrupt(f"unknown chunk compression {compression!r}")
    except Corrupt:
        raise
    except Exception as e:  # zstandard.ZstdError, RuntimeError from lz4: both mean bad compressed bytes
        raise Corrupt(f"{compression} data does not decompress ({e})") from None
    if got != size:
        raise Corrupt(f"chunk decompresses to {got} bytes, declares {size}")
    return pieces[0] if len(pieces) == 1 else b"".join(pieces)


def _frame_checksummed(compression: str, data: bytes) -> bool:
    """Whether a chunk's compressed frame carries its own content checksum (checked while decompressing)."""
    if compression == "zstd":
        return len(data) > 4 and data[:4] == b"\x28\xb5\x2f\xfd" and bool(data[4] & 0x04)
    if compression == "lz4":
        return len(data) > 4 and data[:4] == b"\x04\x22\x4d\x18" and bool(data[4] & 0x04)
    return False


def _lz4_content_size(data: bytes | memoryview) -> int | None:
    """The content size an LZ4 frame header declares, or None (no frame magic, or no size field)."""
    if len(data) < 14 or bytes(data[:4]) != b"\x04\x22\x4d\x18" or not data[4] & 0x08:
        return None
    return int.from_bytes(bytes(data[6:14]), "little")


def _parse_schema(c: _Cursor) -> _Schema:
    sid = c.u16()
    name = c.string()
    enc = c.string()
    c.blob4()
    return _Schema(sid, name, enc)


def _parse_channel(c: _Cursor) -> tuple[int, int, str, str]:
    cid = c.u16()
    sid = c.u16()
    topic = c.string()
    enc = c.string()
    c.string_map()
    return cid, sid, topic, enc


def _keep_schema_or_channel(
    op: int, c: _Cursor, schemas: dict[int, _Schema], channels: dict[int, tuple[int, int, str, str]]
) -> None:
    """Parse a Schema (``op`` OP_SCHEMA) or Channel record body into ``schemas`` / ``channels`` by id.

    A later record with the same id replaces an earlier one; a malformed body raises :class:`Corrupt`.
    """
    if op == OP_SCHEMA:
        s = _parse_schema(c)
        schemas[s.id] = s
    else:
        ch = _parse_channel(c)
        channels[ch[0]] = ch


class McapSource:
    """An MCAP file opened for streaming reads (indexed through its summary, or recovered by a scan).

    Parameters
    ----------
    path : path
        The recording.
    validate_crcs : bool
        Check each chunk's CRC (a mismatch skips the chunk with a warning).
    max_chunk_bytes : int
        Largest uncompressed chunk accepted; bigger declared sizes are treated as corruption.

    Raises
    ------
    UserError
        The file does not exist, is empty, or does not start with the MCAP magic bytes.
    """

    def __init__(
        self, path: str | Path, *, validate_crcs: bool = True, max_chunk_bytes: int = 4 << 30
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise UserError(f"{self.path}: no such recording")
        self.size = self.path.stat().st_size
        self.validate_crcs = validate_crcs
        self.max_chunk_bytes = max_chunk_bytes
        self.report = ReadReport(str(self.path))
        self._schemas: dict[int, _Schema] = {}
        self._channels: dict[int, tuple[int, int, str, str]] = {}
        self.chunks: list[ChunkRef] = []
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self._metadata_offsets: list[int] | None = None
        self.profile = ""
        self.library = ""
        self._order = _OrderTracker(True)
        self.chunks_opened = 0
        with self._open() as f:
            head = f.read(len(MAGIC))
            if self.size == 0:
                raise UserError(f"{self.path}: the file is empty, expected an MCAP recording")
            if head != MAGIC:
                raise UserError(
                    f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)"
                )
            self._read_header(f)
            if not self._open_indexed(f):
                self._open_by_scan(f)
        #: (bad chunks, skipped records) known after opening; more found while reading get a closing total
        self.damage_at_open = (self.report.bad_chunks, self.report.skipped_records)

    def _open(self) -> IO[bytes]:
        try:
            return open(self.path, "rb")  # noqa: SIM115 (used in with-statements)
        except OSError as e:
            raise UserError(f"{self.path}: cannot read the recording ({e.strerror or e})") from None

    # -----------------------------------------------------------------------------------------------------
    @property
    def channels(self) -> dict[int, ChannelInfo]:
        """Declared channels by id, with their schema names (``""`` for schemaless channels)."""
        out = {}
        for cid, (_, sid, topic, enc) in self._channels.items():
            s = self._schemas.get(sid)
            out[cid] = ChannelInfo(cid, topic, enc, sid, s.name if s else "", s.encoding if s else "")
        return out

    def _record_at(self, f: IO[bytes], offset: int) -> tuple[int, int] | None:
        """(opcode, content length) of the record at ``offset`` if it fits in the file, else None."""
        if offset + 9 > self.size:
            return None
        f.seek(offset)
        op, length = _REC_HEAD.unpack(f.read(9))
        if offset + 9 + length > self.size:
            return None
        return op, length

    def _read_header(self, f: IO[bytes]) -> None:
        rec = self._record_at(f, len(MAGIC))
        if rec is None or rec[0] != OP_HEADER or rec[1] > 1 << 20:
            return
        try:
            c = _Cursor(f.read(rec[1]))
            self.profile, self.library = c.string(), c.string()
        except Corrupt:
            pass

    # -----------------------------------------------------------------------------------------------------
    # Indexed open: footer -> summary
    # -----------------------------------------------------------------------------------------------------
    def _open_indexed(self, f: IO[bytes]) -> bool:
        foot_at = self.size - len(MAGIC) - FOOTER_RECORD_SIZE
        if foot_at < len(MAGIC):
            return False
        f.seek(foot_at)
        raw = f.read(FOOTER_RECORD_SIZE + len(MAGIC))
        if raw[-len(MAGIC) :] != MAGIC or raw[0] != OP_FOOTER:
            return False
        op, length = _REC_HEAD.unpack_from(raw)
        if length != 20:
            return False
        summary_start, _offsets_start, summary_crc = struct.unpack_from("<QQI", raw, 9)
        if summary_start == 0 or summary_start < len(MAGIC) or summary_start > foot_at:
            return False
        if foot_at - summary_start > 1 << 31:
            return False
        # The summary section starts right after the Data End record: a cheap check that the footer's
        # offset is real before reading anything it points to.
        f.seek(summary_start - 13)
        if summary_start < len(MAGIC) + 13 or f.read(9) != _REC_HEAD.pack(OP_DATA_END, 4):
            return False
        f.seek(summary_start)
        summary = f.read(foot_at - summary_start)
        if summary_crc:
            crc = zlib.crc32(raw[: 9 + 16], zlib.crc32(summary))
            if crc != summary_crc:
                self.report.warn(f"{self.path}: the summary section fails its CRC; scanning the data section")
                return False
        schemas: dict[int, _Schema] = {}
        channels: dict[int, tuple[int, int, str, str]] = {}
        chunks: list[ChunkRef] = []
        meta_offsets: list[int] = []
        pos = 0
        try:
            while pos < len(summary):
                if pos + 9 > len(summary):
                    raise Corrupt("truncated summary record")
                op, length = _REC_HEAD.unpack_from(summary, pos)
                body = _Cursor(summary, pos + 9, pos + 9 + length)
                if body.end > len(summary):
                    raise Corrupt("summary record runs past the footer")
                if op in (OP_SCHEMA, OP_CHANNEL):
                    _keep_schema_or_channel(op, body, schemas, channels)
                elif op == OP_CHUNK_INDEX:
                    t0, t1, off, clen = body.u64(), body.u64(), body.u64(), body.u64()
                    mio = body.id_map()
                    if off < len(MAGIC) or off + clen > summary_start or clen < 9:
                        raise Corrupt(f"chunk index points outside the data section (offset {off})")
                    chunks.append(ChunkRef(len(chunks), off, clen, t0, t1, True, frozenset(mio), mio))
                elif op == OP_METADATA_INDEX:
                    meta_offsets.append(body.u64())
                pos = body.end
        except Corrupt as e:
            self.report.warn(f"{self.path}: the summary section is damaged ({e}); scanning the data section")
            return False
        if not chunks and not self._data_section_is_empty(f, summary_start):
            return False  # a summary without chunk indexes: scanning finds the messages
        self._schemas, self._channels, self.chunks = schemas, channels, chunks
        self._metadata_offsets = meta_offsets
        self.report.summary = True
        self.report.chunks = len(chunks)
        return True

    def _data_section_is_empty(self, f: IO[bytes], summary_start: int) -> bool:
        rec = self._record_at(f, len(MAGIC))
        if rec is None:
            return False
        nxt = len(MAGIC) + 9 + rec[1]
        nrec = self._record_at(f, nxt)
        return nrec is not None and nrec[0] == OP_DATA_END

    # -----------------------------------------------------------------------------------------------------
    # Recovery open: sequential scan of the data section
    # -----------------------------------------------------------------------------------------------------
    def _open_by_scan(self, f: IO[bytes]) -> None:
        self.report.recovered = True
        pos = len(MAGIC)
        run: ChunkRef | None = None  # current run of top-level messages
        good_messages = 0
        end_of_data = False
        # Our own recorder writes schemas and channels outside chunks and message indexes after each chunk,
        # so its chunks are indexed from their headers here and decompressed only once, when read.
        fast = self.library == "mlrecon"
        index_target: ChunkRef | None = None
        while pos < self.size:
            rec = self._record_at(f, pos)
            if rec is None:
                nxt = self._skip_damaged(f, pos)
                if nxt is None:
                    break
                pos = nxt
                continue
            op, length = rec
            if run is not None and (op != OP_MESSAGE or run.length + 9 + length > _RUN_BYTES):
                self.chunks.append(run)  # runs of top-level messages are read back in pieces of <= 8 MiB
                run = None
            if not self._next_is_plausible(f, pos + 9 + length):
                nxt = self._resync(f, pos + 1)
                if nxt is not None and nxt < pos + 9 + length:
                    self.report.skipped_records += 1
                    self.report.warn(
                        f"{self.path}: a damaged record at offset {pos}; {nxt - pos} bytes skipped",
                        detail=True,
                    )
                    pos = nxt
                    continue
            target, index_target = index_target, None
            if op == OP_CHUNK:
                if fast:
                    index_target = self._index_chunk(f, pos, length)
                else:
                    good = self._scan_chunk(f, pos, length)
                    if good >= 0:
                        good_messages += good
            elif op == OP_MESSAGE_INDEX and target is not None:
                self._attach_message_index(f, pos, length, target)
                index_target = target
            elif op in (OP_SCHEMA, OP_CHANNEL, OP_METADATA):
                self._scan_small_record(f, pos, op, length)
            elif op == OP_MESSAGE:
                t = self._scan_top_level_message(f, pos, length)
                if t is not None:
                    good_messages += 1
                    if run is None:
                        run = ChunkRef(
                            len(self.chunks), pos, 0, t, t, chunked=False, verified=True, messages=0
                        )
                    run.length = pos + 9 + length - run.offset
                    run.start_ns, run.end_ns = min(run.start_ns, t), max(run.end_ns, t)
                    run.messages += 1
            elif op in (OP_DATA_END, OP_FOOTER):
                end_of_data = True
                break
            elif op == 0 or op > 0x7F:
                nxt = self._skip_damaged(f, pos)
                if nxt is None:
                    break
                pos = nxt
                continue
            pos += 9 + length
        if run is not None:
            self.chunks.append(run)
        if fast:
            good_messages += self._count_fast_indexed(f)
        for i, ch in enumerate(self.chunks):
            ch.order = i
        where = "the tail" if not end_of_data else "the summary"
        lost = (
            f"; the last {self.report.tail_lost_bytes} bytes (an incomplete record) were lost"
            if self.report.tail_lost_bytes
            else ""
        )
        damaged = ""
        if self.report.bad_chunks or self.report.skipped_records:
            damaged = (
                f"; {self.report.bad_chunks} damaged chunks and {self.report.skipped_records} damaged "
                "records were skipped"
            )
        self.report.warn(
            f"{self.path}: no readable summary ({where} is missing or damaged): recovered {good_messages} "
            f"messages in {self.report.chunks - self.report.bad_chunks} complete chunks by scanning"
            f"{damaged}{lost}"
        )

    def _next_is_plausible(self, f: IO[bytes], nxt: int) -> bool:
        """True when offset ``nxt`` (where a record's declared length leads) is the end or a valid record."""
        if nxt == self.size:
            return True
        rec = self._record_at(f, nxt)
        return rec is not None and OP_HEADER <= rec[0] <= OP_DATA_END

    def _skip_damaged(self, f: IO[bytes], pos: int) -> int | None:
        """Skip damaged bytes at ``pos``: the next well-formed chunk's offset (reported as skipped), or None.

        None means no chunk follows; the bytes from ``pos`` to the end are then reported as lost.
        """
        nxt = self._resync(f, pos + 1)
        if nxt is None:
            self.report.tail_lost_bytes = self.size - pos
            return None
        self.report.skipped_records += 1
        self.report.warn(f"{self.path}: {nxt - pos} damaged bytes at offset {pos} skipped", detail=True)
        return nxt

    def _resync(self, f: IO[bytes], start: int) -> int | None:
        """Offset of the next well-formed chunk record at or after ``start``, or None."""
        pos = start
        while pos < self.size:
            f.seek(pos)
            block = f.read(_SCAN_BLOCK + 64)
            if not block:
                return None
            i = block.find(b"\x06")
            while 0 <= i < _SCAN_BLOCK:
                if self._plausible_chunk(block[i : i + 64], pos + i):
                    return pos + i
                i = block.find(b"\x06", i + 1)
            pos += _SCAN_BLOCK
        return None

    def _plausible_chunk(self, head: bytes, at: int) -> bool:
        """Whether the bytes ``head`` found at offset ``at`` start a self-consistent chunk record."""
        need = 9 + _CHUNK_FIXED.size + 4
        if len(head) < need:
            return False
        op, length = _REC_HEAD.unpack_from(head)
        if op != OP_CHUNK or at + 9 + length > self.size or length < _CHUNK_FIXED.size + 12:
            return False
        t0, t1, _, _ = _CHUNK_FIXED.unpack_from(head, 9)
        (clen,) = struct.unpack_from("<I", head, 9 + _CHUNK_FIXED.size)
        if clen > 4 or t0 > t1 or len(head) < need + clen + 8:
            return False
        comp = head[need : need + clen].decode("latin-1")
        (rlen,) = struct.unpack_from("<Q", head, need + clen)
        return comp in _COMPRESSIONS and _CHUNK_FIXED.size + 4 + clen + 8 + rlen == length

    def _scan_small_record(self, f: IO[bytes], pos: int, op: int, length: int) -> None:
        if length > 64 << 20:
            self.report.skipped_records += 1
            return
        f.seek(pos + 9)
        c = _Cursor(f.read(length))
        try:
            if op in (OP_SCHEMA, OP_CHANNEL):
                _keep_schema_or_channel(op, c, self._schemas, self._channels)
            else:
                name = c.string()
                self.metadata.append((name, c.string_map()))
        except Corrupt:
            self.report.skipped_records += 1

    def _scan_top_level_message(self, f: IO[bytes], pos: int, length: int) -> int | None:
        if length < _MSG_HEAD.size:
            self.report.skipped_records += 1
            return None
        f.seek(pos + 9)
        cid, _, t, _ = _MSG_HEAD.unpack(f.read(_MSG_HEAD.size))
        return int(t)

    def _index_chunk(self, f: IO[bytes], pos: int, length: int) -> ChunkRef | None:
        """Index one chunk from its header only (checked on reading); None if the header is bad."""
        self.report.chunks += 1
        try:
            t0, t1, *_ = self._chunk_header(f, pos, length)
        except Corrupt as e:
            self.report.bad_chunks += 1
            self.report.skipped_messages = -1
            self.report.warn(f"{self.path}: chunk at offset {pos} skipped ({e})", detail=True)
            return None
        ref = ChunkRef(len(self.chunks), pos, 9 + length, t0, t1, True, message_index_offsets={})
        self.chunks.append(ref)
        return ref

    def _attach_message_index(self, f: IO[bytes], pos: int, length: int, ref: ChunkRef) -> None:
        """Record a message index that follows ``ref``'s chunk: its channel and message count."""
        if length < 6:
            return
        f.seek(pos + 9)
        cid, nbytes = struct.unpack("<HI", f.read(6))
        if nbytes % 16 or 6 + nbytes != length or ref.message_index_offsets is None:
            return
        ref.message_index_offsets[cid] = pos
        ref.messages = max(ref.messages, 0) + nbytes // 16
        ref.channel_ids = frozenset(ref.message_index_offsets)

    def _count_fast_indexed(self, f: IO[bytes]) -> int:
        """Messages of the chunks indexed from headers; chunks without message indexes are opened."""
        total = 0
        keep: list[ChunkRef] = []
        for ref in self.chunks:
            if ref.chunked and ref.messages < 0:
                try:
                    _, _, records = self._load_chunk(f, ref.offset, ref.length - 9)
                    ref.messages = sum(1 for op, _ in _iter_records(records) if op == OP_MESSAGE)
                except Corrupt as e:
                    self.report.bad_chunks += 1
                    self.report.skipped_messages = -1
                    self.report.warn(f"{self.path}: chunk at offset {ref.offset} skipped ({e})", detail=True)
                    continue
            if ref.chunked:
                total += max(ref.messages, 0)  # top-level message runs were counted by the scan
            keep.append(ref)
        self.chunks = keep
        return total

    def _scan_chunk(self, f: IO[bytes], pos: int, length: int) -> int:
        """Verify one chunk during a scan; index it. Returns its message count, or -1 if it is bad."""
        self.report.chunks += 1
        try:
            t0, t1, records = self._load_chunk(f, pos, length)
            n = 0
            for op, body in _iter_records(records):
                if op == OP_MESSAGE:
                    n += 1
                elif op in (OP_SCHEMA, OP_CHANNEL):
                    _keep_schema_or_channel(op, body, self._schemas, self._channels)
        except Corrupt as e:
            self.report.bad_chunks += 1
            self.report.skipped_messages = -1  # unknowable without an index
            self.report.warn(f"{self.path}: chunk at offset {pos} skipped ({e})", detail=True)
            return -1
        self.chunks.append(
            ChunkRef(len(self.chunks), pos, 9 + length, t0, t1, True, verified=True, messages=n)
        )
        return n

    # -----------------------------------------------------------------------------------------------------
    # Reading chunks
    # -----------------------------------------------------------------------------------------------------
    def _chunk_header(self, f: IO[bytes], pos: int, length: int) -> tuple[int, int, int, int, str, int, int]:
        """Check the chunk record header at ``pos`` without reading its data.

        Returns (start_ns, end_ns, uncompressed size, CRC, compression, data offset, data length).
        """
        if pos + 9 + length > self.size or length < _CHUNK_FIXED.size + 12:
            raise Corrupt("chunk record runs past the end of the file")
        f.seek(pos)
        op, declared = _REC_HEAD.unpack(f.read(9))
        if op != OP_CHUNK or declared != length:
            raise Corrupt("no chunk record at the indexed offset")
        head = f.read(min(length, _CHUNK_FIXED.size + 4 + 64))
        t0, t1, usize, crc = _CHUNK_FIXED.unpack_from(head)
        c = _Cursor(head, _CHUNK_FIXED.size)
        comp = c.string()
        n = c.u64()
        if c.pos + n != length:
            raise Corrupt("chunk records do not fill the chunk record")
        if n > self.max_chunk_bytes or usize > self.max_chunk_bytes:
            raise Corrupt(f"chunk declares more than the {self.max_chunk_bytes}-byte limit")
        if comp not in _COMPRESSIONS:
            raise Corrupt(f"unknown chunk compression {comp!r}")
        if t0 > t1:
            raise Corrupt("chunk ends before it starts")
        return t0, t1, usize, crc, comp, pos + 9 + c.pos, n

    def _load_chunk(self, f: IO[bytes], pos: int, length: int) -> tuple[int, int, bytes]:
        """Read, decompress and integrity-check the chunk record at ``pos``: (start_ns, end_ns, records)."""
        t0, t1, usize, crc, comp, at, n = self._chunk_header(f, pos, length)
        f.seek(at)
        data = f.read(n)
        records = _decompress(comp, data, usize, self.max_chunk_bytes)
        if self.validate_crcs and crc and not _frame_checksummed(comp, data) and zlib.crc32(records) != crc:
            raise Corrupt("chunk CRC mismatch")
        return t0, t1, records

    def _count_indexed(self, f: IO[bytes], ref: ChunkRef, channel_ids: set[int] | None) -> int:
        """Messages a chunk held according to its message indexes (-1 if they are unreadable)."""
        if not ref.message_index_offsets:
            return -1
        n = 0
        for cid, off in ref.message_index_offsets.items():
            if channel_ids is not None and cid not in channel_ids:
                continue
            rec = self._record_at(f, off)
            if rec is None or rec[0] != OP_MESSAGE_INDEX or rec[1] < 6:
                return -1
            f.seek(off + 9 + 2)
            (nbytes,) = struct.unpack("<I", f.read(4))
            n += nbytes // 16
        return n

    def _chunk_messages(
        self,
        f: IO[bytes],
        ref: ChunkRef,
        channel_ids: set[int] | None,
        start_ns: int | None,
        end_ns: int | None,
        prefetch: _Prefetch | None = None,
    ) -> list[tuple[int, int, int, int, bytes]]:
        """Messages of one chunk (or run) passing the filters: (log_time, order, index, channel_id, data)."""
        out: list[tuple[int, int, int, int, bytes]] = []
        if ref.chunked:
            try:
                if prefetch is not None:
                    records = prefetch.get(ref, f)
                else:
                    _, _, records = self._load_chunk(f, ref.offset, ref.length - 9)
                it = _iter_records(records)
                items = list(it)
            except Corrupt as e:
                self.report.bad_chunks += 1
                lost = self._count_indexed(f, ref, channel_ids)
                if lost >= 0 and self.report.skipped_messages >= 0:
                    self.report.skipped_messages += lost
                else:
                    self.report.skipped_messages = -1
                what = f"{lost} messages" if lost >= 0 else "its messages"
                self.report.warn(
                    f"{self.path}: chunk at offset {ref.offset} is damaged ({e}); {what} skipped", detail=True
                )
                return out
        else:
            f.seek(ref.offset)
            span = f.read(ref.length)
            items = list(_iter_records(span, lenient=True))
        for index, (op, body) in enumerate(items):
            if op == OP_MESSAGE:
                if body.end - body.pos < _MSG_HEAD.size:
                    self.report.skipped_records += 1
                    continue
                cid, _, t, _ = _MSG_HEAD.unpack_from(body.buf, body.pos)
                if cid not in self._channels:
                    self.report.skipped_records += 1
                    continue
                self._order.note(ref.order, cid, t)
                if channel_ids is not None and cid not in channel_ids:
                    continue
                if (start_ns is not None and t < start_ns) or (end_ns is not None and t >= end_ns):
                    continue
                out.append((t, ref.order, index, cid, bytes(body.buf[body.pos + _MSG_HEAD.size : body.end])))
            elif op == OP_CHANNEL and not ref.verified:
                try:
                    ch = _parse_channel(body)
                    self._channels.setdefault(ch[0], ch)
                except Corrupt:
                    self.report.skipped_records += 1
            elif op == OP_SCHEMA and not ref.verified:
                try:
                    s = _parse_schema(body)
                    self._schemas.setdefault(s.id, s)
                except Corrupt:
                    self.report.skipped_records += 1
        return out

    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[ChannelInfo, int, bytes]]:
        """Stream (channel, log_time_ns, bytes) in log-time order, stable for equal times.

        Parameters
        ----------
        topics : iterable of str, optional
            Only these channels (all when None).
        start_ns, end_ns : int, optional
            Half-open log-time window ``[start_ns, end_ns)`` in nanoseconds.
        """
        wanted = set(topics) if topics is not None else None
        channel_ids = (
            {cid for cid, ch in self._channels.items() if ch[2] in wanted} if wanted is not None else None
        )
        infos = self.channels
        heap: list[tuple[int, int, int, int, bytes]] = []
        for ref in self.chunks:
            if start_ns is not None and ref.end_ns < start_ns:
                continue
            if end_ns is not None and ref.start_ns >= end_ns:
                continue
            if (
                channel_ids is not None
                and ref.channel_ids is not None
                and not (ref.channel_ids & channel_ids)
            ):
                continue
            heap.append((ref.start_ns, ref.order, -1, -1, b""))
        heapq.heapify(heap)
        starts = [h[0] for h in sorted(heap, key=lambda h: h[1])]
        self._order = _OrderTracker(all(a <= b for a, b in zip(starts, starts[1:], strict=False)))
        # the chunk placeholders leave the heap in (start_ns, order) order: that is the order chunks load
        loads = [self.chunks[h[1]] for h in sorted(heap)]
        with self._open() as f, _Prefetch(self, loads) as prefetch:
            while heap:
                t, order, index, cid, data = heapq.heappop(heap)
                if index < 0:
                    ref = self.chunks[order]
                    self.chunks_opened += 1
                    if wanted is not None and channel_ids is not None:
                        channel_ids |= {c for c, ch in self._channels.items() if ch[2] in wanted}
                    for item in self._chunk_messages(f, ref, channel_ids, start_ns, end_ns, prefetch):
                        heapq.heappush(heap, item)
                    if len(infos) != len(self._channels):
                        infos = self.channels
                    continue
                yield infos[cid], t, data
        for cid, n in self._order.counts().items():
            if n and cid in self._channels:
                topic = self._channels[cid][2]
                self.report.out_of_order[topic] = self.report.out_of_order.get(topic, 0) + n

    def read_metadata(self) -> dict[str, dict[str, str]]:
        """All metadata records by name (a later record of one name wins)."""
        if self._metadata_offsets is None:
            return dict(self.metadata)
        out: dict[str, dict[str, str]] = {}
        with self._open() as f:
            for off in self._metadata_offsets:
                rec = self._record_at(f, off)
                if rec is None or rec[0] != OP_METADATA or rec[1] > 64 << 20:
                    self.report.skipped_records += 1
                    continue
                f.seek(off + 9)
                c = _Cursor(f.read(rec[1]))
                try:
                    name = c.string()
                    out[name] = c.string_map()
                except Corrupt:
                    self.report.skipped_records += 1
        return out


class _Prefetch:
    """Reads and decompresses the next chunks of a merge on a background thread ("mcap-read").

    While the caller parses and hands out the messages of one chunk, the next one (in load order) is read,
    decompressed and checked: ``f.read``, zstd, lz4 and ``zlib.crc32`` release the GIL, so this runs on
    another core. At most ``ahead`` chunks wait decompressed, and only chunks of at most ``max_bytes``
    compressed bytes are read ahead, so memory stays bounded; others load when asked for.

    Parameters
    ----------
    src : McapSource
        The source; only its read-only settings are used from the thread (size, limits, CRC switch).
    loads : list of ChunkRef
        Every chunk and run the merge will open, in the order it opens them.
    """

    def __init__(self, src: McapSource, loads: list[ChunkRef], ahead: int = 1, max_bytes: int = 64 << 20):
        self._src = src
        self._todo = collections.deque(r for r in loads if r.chunked and r.length <= max_bytes)
        self._ahead = max(1, ahead)
        self._pending: dict[int, concurrent.futures.Future[bytes]] = {}
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._file: IO[bytes] | None = None
        if len(self._todo) > 1:
            self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mcap-read")
            self._file = src._open()

    def _load(self, ref: ChunkRef) -> bytes:
        assert self._file is not None
        return self._src._load_chunk(self._file, ref.offset, ref.length - 9)[2]

    def _fill(self) -> None:
        while self._pool is not None and self._todo and len(self._pending) < self._ahead:
            ref = self._todo.popleft()
            self._pending[ref.order] = self._pool.submit(self._load, ref)

    def get(self, ref: ChunkRef, f: IO[bytes]) -> bytes:
        """The decompressed records of ``ref`` (raises Corrupt like :meth:`McapSource._load_chunk`).

        A chunk that was not read ahead is read here, from the caller's file ``f``.
        """
        fut = self._pending.pop(ref.order, None)
        if fut is None:
            if self._todo and self._todo[0].order == ref.order:
                self._todo.popleft()
            self._fill()
            return self._src._load_chunk(f, ref.offset, ref.length - 9)[2]
        self._fill()  # start the next one before waiting for this one
        return fut.result()

    def __enter__(self) -> _Prefetch:
        self._fill()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            for fut in self._pending.values():
                fut.cancel()
            self._pool.shutdown(wait=True)
            self._pool = None
        self._pending.clear()
        if self._file is not None:
            self._file.close()
            self._file = None


class _OrderTracker:
    """Counts, per channel, messages whose log time is below an earlier message's in file order.

    Chunks are opened in log-time order; when that is also file order (chunk start times non-decreasing,
    the normal case) a running maximum per channel is exact. Otherwise each chunk keeps its per-channel
    running-maximum records (a non-decreasing list) and the counts are combined in file order at the end.
    """

    def __init__(self, chunks_in_file_order: bool) -> None:
        self.running = chunks_in_file_order
        self._max: dict[int, int] = {}
        self._count: dict[int, int] = {}
        self._chunk_max: dict[tuple[int, int], int] = {}
        self._records: dict[tuple[int, int], array.array[int]] = {}  # 8 bytes a message

    def note(self, order: int, cid: int, t: int) -> None:
        key = cid if self.running else (order, cid)
        table: dict[Any, int] = self._max if self.running else self._chunk_max
        last = table.get(key)
        if last is not None and t < last:
            self._count[cid] = self._count.get(cid, 0) + 1
            return
        table[key] = t
        if not self.running:
            self._records.setdefault((order, cid), array.array("Q")).append(t)

    def counts(self) -> dict[int, int]:
        out = dict(self._count)
        if not self.running:
            prev: dict[int, int] = {}
            for order, cid in sorted(self._records):
                times = self._records[(order, cid)]
                if cid in prev:
                    out[cid] = out.get(cid, 0) + bisect.bisect_left(times, prev[cid])
                prev[cid] = max(prev.get(cid, times[-1]), times[-1])
        return out


def _iter_records(buf: bytes, lenient: bool = False) -> Iterator[tuple[int, _Cursor]]:
    """(opcode, cursor over the record content) for each record in ``buf``; Corrupt on a bad length."""
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 9 > n:
            if lenient:
                return
            raise Corrupt("a record header is cut off inside its chunk")
        op, length = _REC_HEAD.unpack_from(buf, pos)
        if pos + 9 + length > n:
            if lenient:
                return
            raise Corrupt("a record runs past the end of its chunk")
        yield op, _Cursor(buf, pos + 9, pos + 9 + length)
        pos += 9 + length
