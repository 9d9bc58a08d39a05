"""MCAP recording and replay of typed payloads (see :mod:`mlrecon.runtime.messages`).

:class:`Recorder` writes payloads with protobuf schemas (Foxglove's where they exist) into zstd or lz4
chunks, closing a chunk at least every ``flush_interval_s`` of wall time so that a crash loses at most about
that much. :func:`read` streams (channel, log_time_ns, payload) in log-time order without loading the file.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from google.protobuf import descriptor_pb2

from mlrecon.errors import UserError
from mlrecon.runtime import messages

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _file_descriptor_set(proto_cls: Any) -> bytes:
    """Serialized FileDescriptorSet of a message class and all files it depends on (dependencies first)."""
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


class Recorder:
    """Write typed payloads to an MCAP file.

    Parameters
    ----------
    path : path or binary file
        Output file.
    compression : {"zstd", "lz4", "none"}
    chunk_size : int
        Target chunk size in bytes; a chunk also closes after ``flush_interval_s`` of wall time.
    flush_interval_s : float
        Upper bound on the wall time a written message can stay only in memory.
    profile : str
        MCAP profile string written in the header.
    """

    def __init__(
        self,
        path: str | Path | IO[bytes],
        *,
        compression: str = "zstd",
        chunk_size: int = 4 * 1024 * 1024,
        flush_interval_s: float = 1.0,
        profile: str = "",
    ) -> None:
        if compression not in _COMPRESSION:
            raise UserError(f"compression {compression!r} is not one of {', '.join(_COMPRESSION)}")
        self._own = not hasattr(path, "write")
        self._stream: IO[bytes] = open(path, "wb") if self._own else path  # type: ignore[arg-type,assignment]
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._writer.start(profile=profile, library="mlrecon")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[str, int] = {}
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self._closed = False

    def channel_id(self, topic: str, schema_name: str) -> int:
        """Register ``topic`` with ``schema_name`` (idempotent); a topic keeps one schema for good."""
        if topic in self._channels:
            cid, existing = self._channels[topic]
            if existing != schema_name:
                raise ValueError(f"channel {topic} carries {existing}, cannot write {schema_name}")
            return cid
        if schema_name not in self._schemas:
            codec = messages.BY_SCHEMA[schema_name]
            self._schemas[schema_name] = self._writer.register_schema(
                name=schema_name, encoding=SchemaEncoding.Protobuf, data=_file_descriptor_set(codec.proto)
            )
        cid = self._writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=self._schemas[schema_name]
        )
        self._channels[topic] = (cid, schema_name)
        self._seq[topic] = 0
        return cid

    def write(self, topic: str, log_time_ns: int, payload: Any) -> None:
        """Encode and write one payload on ``topic`` at ``log_time_ns``."""
        schema_name, data, _ = messages.encode(payload, log_time_ns)
        self.write_encoded(topic, log_time_ns, schema_name, data)

    def write_encoded(self, topic: str, log_time_ns: int, schema_name: str, data: bytes) -> None:
        """Write already-encoded bytes (the pass-through path of replay)."""
        cid = self.channel_id(topic, schema_name)
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        # publish_time = log_time keeps files byte-identical across runs (wall time would not be).
        self._writer.add_message(
            channel_id=cid, log_time=int(log_time_ns), data=data, publish_time=int(log_time_ns), sequence=seq
        )
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Close the open chunk and push it to disk (what a crash after this point cannot lose)."""
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
        self._stream.flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        if self._own:
            self._stream.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_raw(
    path: str | Path,
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[tuple[str, str, int, bytes]]:
    """Stream (topic, schema name, log_time_ns, bytes) in log-time order."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such recording")
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, msg in reader.iter_messages(
            topics=list(topics) if topics is not None else None,
            start_time=start_ns,
            end_time=end_ns,
            log_time_order=True,
        ):
            yield channel.topic, (schema.name if schema else ""), msg.log_time, msg.data


def read(
    path: str | Path,
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[tuple[str, int, Any]]:
    """Stream decoded (topic, log_time_ns, payload) in log-time order; unknown schemas raise DecodeError."""
    for topic, schema, t, data in read_raw(path, topics, start_ns, end_ns):
        yield topic, t, messages.decode(schema, data)


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """All metadata records of a recording, by name."""
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
