"""PLUS toolkit sequence files: ``.igs.mha`` / ``.seq.mha`` (MetaImage) and ``.igs.nrrd`` (NRRD).

A sequence file holds N image frames stacked along the last axis plus, in its text header, per-frame fields
``Seq_Frame<NNNN>_<Name>`` (transforms ``<From>To<To>Transform`` as 16 row-major numbers in millimetres, their
``...TransformStatus`` OK/INVALID, ``Timestamp`` in seconds, ``ImageStatus`` and any custom field).

:func:`read_sequence` parses either format into a :class:`PlusSequence`; :func:`write_sequence` writes one
back. Field values are kept as the exact strings found in the file, so a read -> write -> read round trip
reproduces every field and every image byte. Malformed input raises :class:`mlrecon.errors.UserError` with
one sentence naming the file and the field.
"""

from __future__ import annotations

import bz2
import gzip
import io
import math
import os
import re
import stat
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Protocol

import numpy as np

from mlrecon.errors import UserError

# MetaImage element types -> numpy dtype (little-endian; byte order applied separately).
MET_TYPES: dict[str, str] = {
    "MET_UCHAR": "u1",
    "MET_CHAR": "i1",
    "MET_USHORT": "u2",
    "MET_SHORT": "i2",
    "MET_UINT": "u4",
    "MET_INT": "i4",
    "MET_ULONG": "u4",
    "MET_LONG": "i4",
    "MET_ULONG_LONG": "u8",
    "MET_LONG_LONG": "i8",
    "MET_FLOAT": "f4",
    "MET_DOUBLE": "f8",
}
_DTYPE_TO_MET = {
    "u1": "MET_UCHAR",
    "i1": "MET_CHAR",
    "u2": "MET_USHORT",
    "i2": "MET_SHORT",
    "u4": "MET_UINT",
    "i4": "MET_INT",
    "u8": "MET_ULONG_LONG",
    "i8": "MET_LONG_LONG",
    "f4": "MET_FLOAT",
    "f8": "MET_DOUBLE",
}
NRRD_TYPES: dict[str, str] = {}
for _names, _code in (
    (("signed char", "int8", "int8_t"), "i1"),
    (("uchar", "unsigned char", "uint8", "uint8_t"), "u1"),
    (("short", "short int", "signed short", "signed short int", "int16", "int16_t"), "i2"),
    (("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), "u2"),
    (("int", "signed int", "int32", "int32_t"), "i4"),
    (("uint", "unsigned int", "uint32", "uint32_t"), "u4"),
    (("longlong", "long long", "long long int", "signed long long", "int64", "int64_t"), "i8"),
    (("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"), "u8"),
    (("float",), "f4"),
    (("double",), "f8"),
):
    for _n in _names:
        NRRD_TYPES[_n] = _code
_DTYPE_TO_NRRD = {
    "i1": "signed char",
    "u1": "unsigned char",
    "i2": "short",
    "u2": "unsigned short",
    "i4": "int",
    "u4": "unsigned int",
    "i8": "long long",
    "u8": "unsigned long long",
    "f4": "float",
    "f8": "double",
}
_NRRD_VECTOR_KINDS = {"vector", "rgb-color", "rgba-color", "3-color", "4-color", "covariant-vector", "list"}

# NRRD basic fields (written "field: value"); everything else is a "key:=value" pair.
NRRD_FIELDS = {
    "content",
    "block size",
    "blocksize",
    "min",
    "max",
    "old min",
    "oldmin",
    "old max",
    "oldmax",
    "space",
    "space dimension",
    "space directions",
    "space origin",
    "space units",
    "spacings",
    "thicknesses",
    "axis mins",
    "axismins",
    "axis maxs",
    "axismaxs",
    "centers",
    "centerings",
    "labels",
    "units",
    "kinds",
    "measurement frame",
    "sample units",
    "sampleunits",
    "line skip",
    "lineskip",
    "byte skip",
    "byteskip",
    "type",
    "dimension",
    "sizes",
    "encoding",
    "endian",
    "data file",
    "datafile",
    "number",
}
MAX_FRAMES = 10_000_000
MAX_HEADER_BYTES = 1 << 30
_CHUNK = 1 << 20
_NRRD_END = re.compile(rb"\r?\n\r?\n")
_FRAME_RE = re.compile(r"^Seq_Frame(\d+)_(.+)$")
# Header keys the writer derives from the image array; they are not copied from ``header``.
_MHA_DERIVED = {
    "NDims",
    "DimSize",
    "ElementType",
    "ElementNumberOfChannels",
    "CompressedData",
    "CompressedDataSize",
    "BinaryData",
    "BinaryDataByteOrderMSB",
    "ByteOrderMSB",
    "ElementDataFile",
    "ElementByteOrderMSB",
    "HeaderSize",
}
_NRRD_DERIVED = {"type", "dimension", "sizes", "encoding", "endian", "data file", "datafile", "byte skip"}


@dataclass
class PlusSequence:
    """A PLUS sequence: image frames, per-frame fields and the file header.

    Attributes
    ----------
    images : np.ndarray
        ``(N, H, W)`` frames (``(N, H, W, C)`` for multi-component pixels, ``(N, D, H, W)`` for volume
        frames) in the file's element type; row ``v`` of a frame is image row ``v``, column ``u`` image
        column ``u``. A tracker-only sequence has ``H == W == 0``.
    frame_fields : list of dict
        One ordered ``{name: value string}`` dict per frame, names without the ``Seq_FrameNNNN_`` prefix.
    header : dict
        Ordered non-frame header fields as strings (``ElementSpacing``, ``UltrasoundImageOrientation``, ...);
        for NRRD files, the NRRD fields and ``key:=value`` pairs.
    path : Path or None
        Where it was read from.
    file_format : {"mha", "nrrd"}
    """

    images: np.ndarray
    frame_fields: list[dict[str, str]]
    header: dict[str, str] = field(default_factory=dict)
    path: Path | None = None
    file_format: str = "mha"

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def name(self) -> str:
        return str(self.path) if self.path is not None else "<sequence>"

    @property
    def dimensions(self) -> tuple[int, ...]:
        """Frame size as MetaImage ``DimSize`` without the frame axis: ``(W, H)`` or ``(W, H, D)``, pixels."""
        shape = self.images.shape[1:]
        if self.images.ndim == 4 and self.components > 1:
            shape = shape[:-1]
        return tuple(int(s) for s in reversed(shape))

    @property
    def components(self) -> int:
        """Components per pixel (1 for B-mode, 3 for RGB)."""
        n = self.header.get("ElementNumberOfChannels")
        if n is not None:
            try:
                return int(n)
            except ValueError:
                return 1
        return 1

    @property
    def spacing(self) -> np.ndarray:
        """``ElementSpacing`` as float64 ``(3,)`` (mm per pixel along u, v, frame axis); ones if absent."""
        return _floats_or(self.header.get("ElementSpacing"), 3, 1.0)

    @property
    def orientation(self) -> str:
        """``UltrasoundImageOrientation`` (e.g. ``"MF"``, ``"MFA"``); ``""`` if absent."""
        return self.header.get("UltrasoundImageOrientation", "")

    @property
    def timestamps(self) -> np.ndarray:
        """``(N,)`` float64 frame timestamps in seconds (NaN where a frame has none)."""
        out = np.full(len(self), np.nan)
        for i, f in enumerate(self.frame_fields):
            v = f.get("Timestamp")
            if v is not None:
                try:
                    out[i] = float(v)
                except ValueError as e:
                    raise UserError(
                        f"{self.name}: Seq_Frame{i:04d}_Timestamp is {v!r}, expected a number of seconds"
                    ) from e
        return out

    @property
    def image_status(self) -> np.ndarray:
        """``(N,)`` bool: frame's ``ImageStatus`` is OK (frames with no ImageStatus field count as OK)."""
        return np.array([f.get("ImageStatus", "OK").strip().upper() == "OK" for f in self.frame_fields], bool)

    def field_names(self) -> list[str]:
        """Every per-frame field name present in any frame, in first-seen order."""
        seen: dict[str, None] = {}
        for f in self.frame_fields:
            for k in f:
                seen.setdefault(k, None)
        return list(seen)

    def transform_names(self) -> list[str]:
        """Transform names present (``"ProbeToTracker"``, ...), without the ``Transform`` suffix."""
        return [k[: -len("Transform")] for k in self.field_names() if k.endswith("Transform") and "To" in k]

    def transform(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame transform ``name`` (``"ProbeToTracker"`` or ``"ProbeToTrackerTransform"``).

        Returns
        -------
        matrices : np.ndarray
            ``(N, 4, 4)`` float64, millimetres; identity where a frame lacks the field.
        status : np.ndarray
            ``(N,)`` bool: the field is present, parses, and its ``...TransformStatus`` is OK (or absent).
        """
        key = name if name.endswith("Transform") else name + "Transform"
        if not any(key in f for f in self.frame_fields):
            have = ", ".join(self.transform_names()) or "none"
            raise UserError(f"{self.name} has no per-frame field {key} (transforms present: {have})")
        n = len(self)
        mats = np.tile(np.eye(4), (n, 1, 1))
        ok = np.zeros(n, bool)
        for i, f in enumerate(self.frame_fields):
            v = f.get(key)
            if v is None:
                continue
            m = parse_matrix(v)
            if m is None:
                raise UserError(f"{self.name}: Seq_Frame{i:04d}_{key} is not 16 numbers ({v[:60]!r})")
            mats[i] = m
            ok[i] = f.get(key + "Status", "OK").strip().upper() == "OK"
        return mats, ok

    def set_transform(self, name: str, matrices: np.ndarray, status: np.ndarray | None = None) -> None:
        """Set per-frame transform ``name`` from ``(N, 4, 4)`` mm matrices and ``(N,)`` bool status."""
        key = name if name.endswith("Transform") else name + "Transform"
        matrices = np.asarray(matrices, float)
        st = np.ones(len(self), bool) if status is None else np.asarray(status, bool)
        for i, f in enumerate(self.frame_fields):
            f[key] = format_matrix(matrices[i])
            f[key + "Status"] = "OK" if st[i] else "INVALID"


def parse_matrix(text: str) -> np.ndarray | None:
    """16 whitespace-separated numbers (row-major) -> ``(4, 4)`` float64, or None if it is not that."""
    parts = text.split()
    if len(parts) != 16:
        return None
    try:
        m = np.array([float(p) for p in parts]).reshape(4, 4)
    except ValueError:
        return None
    if not np.all(np.isfinite(m)):
        return None
    return m


def format_matrix(m: np.ndarray) -> str:
    """``(4, 4)`` matrix -> 16 row-major numbers, printed with round-trip precision."""
    return " ".join(repr(float(x)) for x in np.asarray(m, float).reshape(16))


def _floats_or(text: str | None, n: int, default: float) -> np.ndarray:
    out = np.full(n, default)
    if text:
        try:
            vals = [float(p) for p in text.split()]
        except ValueError:
            return out
        k = min(n, len(vals))
        out[:k] = vals[:k]
    return out


# ---------------------------------------------------------------------------------------------- reading


def read_sequence(path: str | Path) -> PlusSequence:
    """Read a PLUS sequence file (``.mha``/``.mhd`` MetaImage or ``.nrrd``/``.nhdr`` NRRD).

    Only the header and as many data bytes as the header's sizes need are read, so a file far larger than
    its header says (or a device named as ``ElementDataFile``) never reads without bound.

    Parameters
    ----------
    path : path
        The file. MetaImage data may be LOCAL, zlib-compressed (``CompressedData = True``) or in a separate
        file named by ``ElementDataFile``; NRRD data raw, gzip or bzip2, attached or detached.

    Returns
    -------
    PlusSequence

    Raises
    ------
    UserError
        If the file is missing or not a regular file, or its header or data is malformed (one sentence
        naming file and field).
    """
    p = Path(path)
    with _open_regular(p, f"{p}", "sequence file") as f:
        try:
            head = _read_header(f, str(p))
            return _parse(head, f, str(p), p.parent, p)
        except OSError as e:
            raise UserError(f"{p} cannot be read ({e.strerror or e}), expected a PLUS sequence file") from e


def parse_sequence_bytes(
    data: bytes, name: str = "<sequence>", base_dir: Path | None = None, path: Path | None = None
) -> PlusSequence:
    """Parse a sequence file already in memory; the format is told by its first bytes (``NRRD`` or not)."""
    return _parse(data, io.BytesIO(data), name, base_dir, path)


def _parse(head: bytes, src: BinaryIO, name: str, base_dir: Path | None, path: Path | None) -> PlusSequence:
    if head[:4] == b"NRRD":
        return _parse_nrrd(head, src, name, base_dir, path)
    return _parse_mha(head, src, name, base_dir, path)


def _open_regular(p: Path, name: str, kind: str) -> BinaryIO:
    """Open ``p`` for reading if it is a regular file; anything else is one :class:`UserError` sentence.

    ``name`` starts the sentence (the path, or the header field naming it); ``kind`` is what was expected
    (``"sequence file"``, ``"data file"``).
    """
    try:
        st = os.stat(p)
    except FileNotFoundError as e:
        raise UserError(f"{name}: no such {kind}") from e
    except OSError as e:
        raise UserError(f"{name} cannot be read ({e.strerror}), expected a PLUS {kind}") from e
    if stat.S_ISDIR(st.st_mode):
        raise UserError(f"{name} is a directory, expected a PLUS {kind}")
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"{name} is not a regular file (a device, pipe or socket), expected a PLUS {kind}")
    try:
        return open(p, "rb")  # noqa: SIM115 - returned to the caller's with-block
    except OSError as e:
        raise UserError(f"{name} cannot be read ({e.strerror}), expected a PLUS {kind}") from e


def _read_header(f: BinaryIO, name: str) -> bytes:
    """The start of a sequence file up to the end of its header (MetaImage: through the
    ``ElementDataFile`` line; NRRD: through the first empty line), or the whole file if it has no end.

    Reads in 1 MiB chunks and scans only the new bytes; a header longer than :data:`MAX_HEADER_BYTES`
    is one :class:`UserError` sentence.
    """
    buf = bytearray()
    scanned = 0  # MetaImage: start of the first line not yet checked
    nrrd: bool | None = None
    while True:
        chunk = f.read(_CHUNK)
        buf += chunk
        if nrrd is None and (len(buf) >= 4 or not chunk):
            nrrd = bytes(buf[:4]) == b"NRRD"
        if nrrd:
            m = _NRRD_END.search(buf, max(0, scanned - 3))
            if m is not None:
                return bytes(buf[: m.end()])
            scanned = len(buf)
        elif nrrd is not None:
            while True:
                nl = buf.find(b"\n", scanned)
                if nl < 0:
                    break
                if bytes(buf[scanned:nl]).lstrip().startswith(b"ElementDataFile"):
                    return bytes(buf[: nl + 1])
                scanned = nl + 1
        if not chunk:
            return bytes(buf)
        if len(buf) > MAX_HEADER_BYTES:
            what = "an empty line" if nrrd else "an ElementDataFile line"
            raise UserError(
                f"{name}: no end of header ({what}) in the first {MAX_HEADER_BYTES >> 20} MiB, "
                "expected a PLUS sequence file"
            )


def _split_header(data: bytes, name: str, last_key: bytes) -> tuple[list[str], int]:
    """Lines of a MetaImage header up to and including the ``last_key`` line, and the data offset."""
    lines: list[str] = []
    pos = 0
    n = len(data)
    while pos < n:
        end = data.find(b"\n", pos)
        if end < 0:
            end = n
        raw = data[pos:end]
        line = raw.decode("latin-1").rstrip("\r")
        lines.append(line)
        pos = end + 1
        if raw.lstrip().startswith(last_key):
            return lines, min(pos, n)
    raise UserError(f"{name}: header has no ElementDataFile field (not a MetaImage sequence file)")


class _Decompressor(Protocol):
    def decompress(self, data: bytes, max_length: int = ..., /) -> bytes: ...


def _read_data(
    src: BinaryIO,
    start: int,
    limit: int | None,
    nbytes: int,
    decompressor: Callable[[], _Decompressor] | None,
) -> tuple[bytes, int, bool]:
    """Read the image data of a sequence from ``src``, never more than the header's sizes need.

    Parameters
    ----------
    src : binary file
        Positioned anywhere; the data starts at byte ``start``.
    start : int
        Offset of the data in ``src``, bytes.
    limit : int or None
        Stored bytes available to read (``CompressedDataSize``), or None for up to the end of ``src``.
    nbytes : int
        Bytes of pixel data the header's sizes and element type need; output is capped at this.
    decompressor : callable or None
        None for raw data; else a factory of zlib/gzip/bz2 decompressor objects.

    Returns
    -------
    data : bytes
        At most ``nbytes`` bytes (fewer if the file or stream ends early).
    consumed : int
        Stored bytes read from ``src``.
    more : bool
        Compressed data only: the stream decompresses to more than ``nbytes`` (a size mismatch). Raw data
        beyond ``nbytes`` is not read (MetaIO ignores it too).
    """
    src.seek(start)
    if decompressor is None:
        want = nbytes if limit is None else min(nbytes, limit)
        data = src.read(want)
        return data, len(data), False
    out = bytearray()
    consumed = 0
    d = decompressor()
    pending = b""
    cap = nbytes + 1  # one byte more than needed tells a stream that holds more than the header says
    while len(out) < cap:
        if not pending:
            room = _CHUNK if limit is None else min(_CHUNK, limit - consumed)
            pending = src.read(room) if room > 0 else b""
            consumed += len(pending)
        if not pending and not _has_buffered_output(d):
            break
        out += d.decompress(pending, cap - len(out))
        pending = _leftover(d)
        if getattr(d, "eof", False):
            pending = bytes(getattr(d, "unused_data", b"")) + pending
            if not pending.startswith((b"\x1f\x8b", b"BZh")):
                break  # trailing bytes after the stream, not another gzip/bzip2 member
            d = decompressor()  # concatenated gzip / bzip2 members
    return bytes(out[:nbytes]), consumed, len(out) > nbytes


def _gzip_decompressor() -> _Decompressor:
    """A zlib decompressor for one gzip member (``wbits = 16 + 15``)."""
    return zlib.decompressobj(16 + zlib.MAX_WBITS)


def _has_buffered_output(d: _Decompressor) -> bool:
    """A bz2 decompressor may hold output beyond ``max_length`` while needing no input."""
    return isinstance(d, bz2.BZ2Decompressor) and not d.needs_input and not d.eof


def _leftover(d: _Decompressor) -> bytes:
    """Input a zlib decompressor did not consume because ``max_length`` was reached."""
    tail = getattr(d, "unconsumed_tail", b"")
    return bytes(tail)


def _parse_mha(
    data: bytes, src: BinaryIO, name: str, base_dir: Path | None, path: Path | None
) -> PlusSequence:
    lines, offset = _split_header(data, name, b"ElementDataFile")
    header: dict[str, str] = {}
    frames: dict[int, dict[str, str]] = {}
    for ln, line in enumerate(lines, 1):
        if not line.strip():
            continue
        if "=" not in line:
            raise UserError(f"{name}: header line {ln} ({line[:40]!r}) is not 'Key = Value'")
        key, value = line.split("=", 1)
        key = key.strip()
        value = value.strip()
        if not key:
            raise UserError(f"{name}: header line {ln} has an empty field name")
        m = _FRAME_RE.match(key)
        if m:
            frames.setdefault(int(m.group(1)), {})[m.group(2)] = value
        else:
            header[key] = value

    dims = _ints(header, "DimSize", name)
    ndims = _int(header, "NDims", name, default=len(dims))
    if ndims != len(dims) or ndims < 2:
        raise UserError(
            f"{name}: NDims is {ndims} but DimSize has {len(dims)} values, expected matching >= 2"
        )
    etype = header.get("ElementType", "")
    if etype not in MET_TYPES:
        raise UserError(f"{name}: ElementType {etype!r} is not one of {', '.join(MET_TYPES)}")
    ncomp = _int(header, "ElementNumberOfChannels", name, default=1)
    if ncomp < 1 or ncomp > 64:
        raise UserError(f"{name}: ElementNumberOfChannels is {ncomp}, expected 1 to 64")
    msb = _bool(header.get("BinaryDataByteOrderMSB", header.get("ByteOrderMSB", "False")))
    dtype = np.dtype(MET_TYPES[etype]).newbyteorder(">" if msb else "<")
    if ndims == 2:
        dims = [*dims, 1]
    nframes, shape, count, nbytes = _frame_layout(
        dims, ncomp, dtype, name, f"DimSize {header['DimSize']!r} asks"
    )

    datafile = header.get("ElementDataFile", "LOCAL")
    compressed = _bool(header.get("CompressedData", "False")) and nbytes > 0
    limit: int | None = None
    if compressed and "CompressedDataSize" in header:
        limit = _int(header, "CompressedDataSize", name, default=0)
        if limit < 0:
            raise UserError(f"{name}: CompressedDataSize is {limit}, expected a byte count")
    inflate = zlib.decompressobj if compressed else None
    what = "image data" if not compressed else "decompressed image data"
    try:
        if datafile.upper() == "LOCAL":
            payload, stored, more = _read_data(src, offset, limit, nbytes, inflate)
        else:
            if base_dir is None:
                raise UserError(
                    f"{name}: ElementDataFile {datafile!r} names a separate file but none can be read"
                )
            dpath = base_dir / datafile
            what = f"ElementDataFile {datafile!r} ({'decompressed ' if compressed else ''}data)"
            label = f"{name}: ElementDataFile {datafile!r} ({dpath})"
            with _open_regular(dpath, label, "data file") as df:
                try:
                    payload, stored, more = _read_data(df, 0, limit, nbytes, inflate)
                except OSError as e:
                    raise UserError(f"{label} cannot be read ({e.strerror})") from e
    except zlib.error as e:
        raise UserError(f"{name}: CompressedData is True but the image data is not valid zlib ({e})") from e
    if limit is not None and len(payload) < nbytes:
        where = "follow the header" if datafile.upper() == "LOCAL" else f"are in {datafile!r}"
        found = f"only {stored} compressed bytes {where}, which" if stored < limit else "those bytes"
        raise UserError(
            f"{name}: CompressedDataSize is {limit} but {found} decompress to {len(payload)} of the "
            f"{nbytes} bytes DimSize/ElementType need"
        )
    if more:
        raise UserError(
            f"{name}: the compressed image data decompresses to more than the {nbytes} bytes "
            f"DimSize {header['DimSize']!r} and ElementType {etype} need"
        )
    images = _array_from(payload, dtype, count, shape, name, what)
    fields = _frames_list(frames, nframes, name)
    return PlusSequence(images, fields, header, path, "mha")


def _parse_nrrd(
    data: bytes, src: BinaryIO, name: str, base_dir: Path | None, path: Path | None
) -> PlusSequence:
    # The header ends at the first empty line.
    m = re.search(rb"\r?\n\r?\n", data)
    if m is None:
        raw_header, offset = data, len(data)
    else:
        raw_header, offset = data[: m.start()], m.end()
    lines = raw_header.decode("latin-1").replace("\r", "").split("\n")
    if not lines[0].startswith("NRRD"):
        raise UserError(f"{name}: first line {lines[0][:20]!r} is not an NRRD magic line")
    header: dict[str, str] = {}
    frames: dict[int, dict[str, str]] = {}
    for ln, line in enumerate(lines[1:], 2):
        if not line or line.startswith("#"):
            continue
        if ":=" in line:
            key, value = line.split(":=", 1)
            key = key.strip()
            fm = _FRAME_RE.match(key)
            if fm:
                frames.setdefault(int(fm.group(1)), {})[fm.group(2)] = value.strip()
            else:
                header[key] = value.strip()
        elif ":" in line and line.split(":", 1)[0].strip().lower() in NRRD_FIELDS:
            key, value = line.split(":", 1)
            header[key.strip().lower()] = value.strip()
        else:
            raise UserError(
                f"{name}: NRRD header line {ln} ({line[:40]!r}) is neither 'field: value' nor 'k:=v'"
            )
    tname = header.get("type", "")
    if tname not in NRRD_TYPES:
        raise UserError(f"{name}: NRRD type {tname!r} is not a supported scalar type")
    dims = _ints(header, "sizes", name)
    ndim = _int(header, "dimension", name, default=len(dims))
    if ndim != len(dims) or ndim < 1:
        raise UserError(f"{name}: NRRD dimension is {ndim} but sizes has {len(dims)} values")
    kinds = header.get("kinds", "").lower().split()
    ncomp = 1
    if len(kinds) == len(dims) and kinds[0] in _NRRD_VECTOR_KINDS and len(dims) >= 3:
        ncomp = dims[0]
        dims = dims[1:]
    if len(dims) == 1:
        dims = [*dims, 1]
    if len(dims) == 2:
        dims = [*dims, 1]
    endian = header.get("endian", "little")
    dtype = np.dtype(NRRD_TYPES[tname]).newbyteorder(">" if endian == "big" else "<")
    nframes, shape, count, nbytes = _frame_layout(
        dims, ncomp, dtype, name, f"NRRD sizes {header['sizes']!r} ask"
    )
    datafile = header.get("data file", header.get("datafile"))
    enc = header.get("encoding", "raw").lower()
    inflate: Callable[[], _Decompressor] | None
    if enc in ("gzip", "gz"):
        inflate = _gzip_decompressor
    elif enc in ("bzip2", "bz2"):
        inflate = bz2.BZ2Decompressor
    elif enc == "raw":
        inflate = None
    else:
        raise UserError(f"{name}: NRRD encoding {enc!r} is not raw, gzip or bzip2")
    skip = _int(header, "byte skip", name, default=0) if enc == "raw" and "byte skip" in header else 0
    if skip < -1:
        raise UserError(f"{name}: NRRD byte skip is {skip}, expected -1 or a byte count")
    what = "NRRD data"

    def payload_of(f: BinaryIO, start: int) -> bytes:
        if skip == -1:
            end = f.seek(0, io.SEEK_END)
            start = max(start, end - nbytes)
        else:
            start += skip
        if nbytes == 0:
            return b""
        try:
            out, _, more = _read_data(f, start, None, nbytes, inflate)
        except (OSError, EOFError, ValueError, zlib.error) as e:
            raise UserError(f"{name}: NRRD data is not valid {enc} ({e})") from e
        if more:
            raise UserError(
                f"{name}: the {enc} NRRD data decompresses to more than the {nbytes} bytes "
                f"sizes {header['sizes']!r} and type {tname!r} need"
            )
        return out

    if datafile:
        if base_dir is None:
            raise UserError(f"{name}: NRRD 'data file' {datafile!r} is detached but cannot be read")
        dpath = base_dir / datafile
        what = f"NRRD 'data file' {datafile!r}"
        with _open_regular(dpath, f"{name}: NRRD 'data file' {datafile!r} ({dpath})", "data file") as df:
            payload = payload_of(df, 0)
    else:
        payload = payload_of(src, offset)
    images = _array_from(payload, dtype, count, shape, name, what)
    fields = _frames_list(frames, nframes, name)
    return PlusSequence(images, fields, header, path, "nrrd")


def _frame_layout(
    dims: list[int], ncomp: int, dtype: np.dtype, name: str, sizes: str
) -> tuple[int, tuple[int, ...], int, int]:
    """Array layout of a sequence's image data, checked against the size limits.

    Parameters
    ----------
    dims : list of int
        Image dimensions as the header lists them, fastest first, the frame count last (at least 2 entries).
    ncomp : int
        Components per pixel (the array gets a last axis of that length when above 1).
    dtype : np.dtype
        Element type, with its byte order.
    name : str
        File name for the error messages.
    sizes : str
        The size field as the messages quote it, with its verb (``"DimSize '4 4 2' asks"``).

    Returns
    -------
    nframes : int
        Number of frames.
    shape : tuple of int
        ``(nframes, ..., rows, columns[, ncomp])`` array shape.
    count : int
        Number of elements.
    nbytes : int
        Bytes of image data.
    """
    nframes = dims[-1]
    if nframes > MAX_FRAMES:
        raise UserError(
            f"{name}: {nframes} frames (last size of the image dimensions), at most {MAX_FRAMES} supported"
        )
    frame_shape = tuple(reversed(dims[:-1]))
    shape = (nframes, *frame_shape) + ((ncomp,) if ncomp > 1 else ())
    count = math.prod(shape)
    nbytes = count * dtype.itemsize
    if nbytes > 1 << 34:
        raise UserError(f"{name}: {sizes} for {nbytes} bytes, more than 16 GiB")
    return nframes, shape, count, nbytes


def _array_from(
    payload: bytes, dtype: np.dtype, count: int, shape: tuple[int, ...], name: str, what: str
) -> np.ndarray:
    need = count * dtype.itemsize
    if len(payload) < need:
        raise UserError(f"{name}: {what} has {len(payload)} bytes, DimSize/ElementType need {need}")
    arr = np.frombuffer(payload, dtype=dtype, count=count).reshape(shape)
    return arr.astype(dtype.newbyteorder("="), copy=True)


def _frames_list(frames: dict[int, dict[str, str]], nframes: int, name: str) -> list[dict[str, str]]:
    if frames and max(frames) >= nframes:
        raise UserError(
            f"{name}: header has Seq_Frame{max(frames):04d} fields but DimSize says {nframes} frames"
        )
    return [frames.get(i, {}) for i in range(nframes)]


def _ints(header: dict[str, str], key: str, name: str) -> list[int]:
    text = header.get(key)
    if text is None:
        raise UserError(f"{name}: header has no {key} field")
    try:
        vals = [int(v) for v in text.split()]
    except ValueError as e:
        raise UserError(f"{name}: {key} is {text[:40]!r}, expected whole numbers") from e
    if not vals or any(v < 0 for v in vals):
        raise UserError(f"{name}: {key} is {text[:40]!r}, expected non-negative whole numbers")
    return vals


def _int(header: dict[str, str], key: str, name: str, default: int) -> int:
    text = header.get(key)
    if text is None:
        return default
    try:
        return int(text.strip())
    except ValueError as e:
        raise UserError(f"{name}: {key} is {text[:40]!r}, expected a whole number") from e


def _bool(text: str) -> bool:
    return text.strip().lower() in ("true", "1", "yes", "on")


# ---------------------------------------------------------------------------------------------- writing


def write_sequence(seq: PlusSequence, path: str | Path, compress: bool = True) -> Path:
    """Write ``seq`` as a PLUS sequence file; ``.nrrd`` suffix -> NRRD, anything else -> MetaImage.

    Parameters
    ----------
    seq : PlusSequence
        Frames and fields; header fields describing the data layout are derived from ``seq.images``.
    path : path
        Output file (``.igs.mha``, ``.seq.mha``, ``.igs.nrrd``).
    compress : bool
        zlib (MetaImage) / gzip (NRRD) image data.

    Returns
    -------
    Path
    """
    p = Path(path)
    blob = _nrrd_bytes(seq, compress) if p.suffix.lower() in (".nrrd", ".nhdr") else _mha_bytes(seq, compress)
    p.write_bytes(blob)
    return p


def _layout(seq: PlusSequence) -> tuple[list[int], int, np.ndarray]:
    imgs = np.ascontiguousarray(seq.images)
    if imgs.dtype.str[1:] not in _DTYPE_TO_MET:
        raise UserError(f"{seq.name}: pixel type {imgs.dtype} cannot be written to a PLUS sequence file")
    ncomp = seq.components if imgs.ndim == 4 and seq.components > 1 else 1
    frame_shape = imgs.shape[1 : imgs.ndim - (1 if ncomp > 1 else 0)]
    dims = [int(s) for s in reversed(frame_shape)] + [int(imgs.shape[0])]
    return dims, ncomp, imgs.astype(imgs.dtype.newbyteorder("<"), copy=False)


def _frame_lines(seq: PlusSequence, sep: str) -> Iterable[str]:
    for i, f in enumerate(seq.frame_fields):
        for k, v in f.items():
            yield f"Seq_Frame{i:04d}_{k}{sep}{v}"


def _mha_bytes(seq: PlusSequence, compress: bool) -> bytes:
    dims, ncomp, imgs = _layout(seq)
    raw = imgs.tobytes()
    payload = zlib.compress(raw, 6) if compress else raw
    head: dict[str, str] = {"ObjectType": "Image", "NDims": str(len(dims))}
    src = {k: v for k, v in seq.header.items() if k not in _MHA_DERIVED}
    if seq.file_format != "mha":
        src = {k: v for k, v in src.items() if k[:1].isupper()}  # NRRD fields are lower-case: drop them
    for k in ("AnatomicalOrientation",):
        if k in src:
            head[k] = src.pop(k)
    head["BinaryData"] = "True"
    head["BinaryDataByteOrderMSB"] = "False"
    for k in ("CenterOfRotation",):
        if k in src:
            head[k] = src.pop(k)
    head["CompressedData"] = "True" if compress else "False"
    if compress:
        head["CompressedDataSize"] = str(len(payload))
    head["DimSize"] = " ".join(str(d) for d in dims)
    if ncomp > 1:
        head["ElementNumberOfChannels"] = str(ncomp)
    head.update(src)
    head.setdefault("ElementSpacing", "1 1 1")
    head["ElementType"] = _DTYPE_TO_MET[imgs.dtype.str[1:]]
    text = [f"{k} = {v}" for k, v in head.items()]
    text.extend(_frame_lines(seq, " = "))
    text.append("ElementDataFile = LOCAL")
    return ("\n".join(text) + "\n").encode("latin-1") + payload


def _nrrd_bytes(seq: PlusSequence, compress: bool) -> bytes:
    dims, ncomp, imgs = _layout(seq)
    raw = imgs.tobytes()
    payload = gzip.compress(raw, 6, mtime=0) if compress else raw
    sizes = ([ncomp] if ncomp > 1 else []) + dims
    kinds = (["vector"] if ncomp > 1 else []) + ["domain"] * (len(dims) - 1) + ["list"]
    lines = [
        "NRRD0005",
        "# Complete NRRD file format specification at:",
        "# http://teem.sourceforge.net/nrrd/format.html",
        f"type: {_DTYPE_TO_NRRD[imgs.dtype.str[1:]]}",
        f"dimension: {len(sizes)}",
        f"sizes: {' '.join(str(s) for s in sizes)}",
        f"kinds: {' '.join(kinds)}",
        f"encoding: {'gzip' if compress else 'raw'}",
        "endian: little",
    ]
    for k, v in seq.header.items():
        if seq.file_format == "nrrd" and (k in _NRRD_DERIVED or k == "kinds"):
            continue
        if seq.file_format == "mha" and k in _MHA_DERIVED | {"ObjectType", "Kinds"}:
            continue
        lines.append(f"{k}: {v}" if seq.file_format == "nrrd" and k in NRRD_FIELDS else f"{k}:={v}")
    lines.extend(_frame_lines(seq, ":="))
    return ("\n".join(lines) + "\n\n").encode("latin-1") + payload
