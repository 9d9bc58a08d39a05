"""``mlrecon inspect REC.mcap [--json]``: per channel its schema, count, first/last log time, rate and digest.

The digest is the sha256 of the channel's payload bytes concatenated in log-time order (ties in file order),
so two recordings with identical channels have identical digests whatever their chunking or compression.
Works on files without a summary (a killed recorder): they are recovered by a scan and ``summary`` is false.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from mlrecon.io.mcap_io import warn_skipped
from mlrecon.io.mcap_recover import McapSource, RecordingWarning


class _Progress:
    """A one-line progress report on stderr, shown only once the work has taken more than a second."""

    def __init__(self, label: str, total: int) -> None:
        self.label, self.total = label, max(total, 1)
        self.t0 = self.last = time.monotonic()
        self.shown = False

    def update(self, done: int, messages: int) -> None:
        now = time.monotonic()
        if now - self.last < 0.5 or now - self.t0 < 1.0:
            return
        self.last, self.shown = now, True
        print(
            f"\r{self.label}: {100 * done / self.total:5.1f} % ({messages} messages)", end="", file=sys.stderr
        )

    def done(self) -> None:
        if self.shown:
            print(file=sys.stderr)


def summarize(path: str | Path, *, progress: bool = False) -> dict[str, Any]:
    """Summarise a recording.

    Parameters
    ----------
    path : path
        The MCAP file.
    progress : bool
        Print a progress line on stderr when this takes more than a second.

    Returns
    -------
    dict
        ``{"summary": bool, "channels": {topic: {"schema", "count", "start_ns", "end_ns", "rate_hz",
        "sha256"}}, "recovered": bool, "metadata": {name: {key: value}}, "out_of_order": {topic: n},
        "damage": {...}, "warnings": [str], "file": str, "size_bytes": int}``. ``rate_hz`` is
        (count - 1) / (end - start), 0 for fewer than two messages or no time span.

    Raises
    ------
    UserError
        The file is missing or not an MCAP file.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        src = McapSource(path)
        acc: dict[str, dict[str, Any]] = {}
        hashes: dict[str, Any] = {}
        bar = _Progress(f"inspect {src.path.name}", len(src.chunks)) if progress else None
        n = 0
        for ch, t, data in src.messages():
            a = acc.get(ch.topic)
            if a is None:
                a = acc[ch.topic] = {"schema": ch.schema_name, "count": 0, "start_ns": t, "end_ns": t}
                hashes[ch.topic] = hashlib.sha256()
            a["count"] += 1
            a["end_ns"] = t  # log-time order: the last one seen is the latest
            hashes[ch.topic].update(data)
            n += 1
            if bar is not None and n % 256 == 0:
                bar.update(src.chunks_opened, n)
        if bar is not None:
            bar.done()
        warn_skipped(src)
        metadata = src.read_metadata()
    # Channels declared but without messages are listed too (count 0).
    for info in src.channels.values():
        if info.topic not in acc:
            acc[info.topic] = {"schema": info.schema_name, "count": 0, "start_ns": 0, "end_ns": 0}
            hashes[info.topic] = hashlib.sha256()
    channels = {}
    for topic in sorted(acc):
        a = acc[topic]
        span = (a["end_ns"] - a["start_ns"]) / 1e9
        a["rate_hz"] = (a["count"] - 1) / span if a["count"] > 1 and span > 0 else 0.0
        a["sha256"] = hashes[topic].hexdigest()
        channels[topic] = {k: a[k] for k in ("schema", "count", "start_ns", "end_ns", "rate_hz", "sha256")}
    r = src.report
    return {
        "file": str(src.path),
        "size_bytes": src.size,
        "summary": r.summary,
        "recovered": r.recovered,
        "channels": channels,
        "metadata": metadata,
        "out_of_order": dict(sorted(r.out_of_order.items())),
        "damage": {
            "chunks": r.chunks,
            "bad_chunks": r.bad_chunks,
            "skipped_messages": r.skipped_messages,
            "skipped_records": r.skipped_records,
            "tail_lost_bytes": r.tail_lost_bytes,
        },
        "warnings": list(r.warnings),
    }


def format_table(info: dict[str, Any]) -> str:
    """The human-readable report: a header and an aligned table of channels."""
    lines = [
        f"file      {info['file']} ({info['size_bytes']} bytes)",
        "summary   " + ("yes" if info["summary"] else "no (recovered by scanning the data section)"),
    ]
    d = info["damage"]
    if d["bad_chunks"] or d["skipped_records"] or d["tail_lost_bytes"]:
        lost = "unknown" if d["skipped_messages"] < 0 else str(d["skipped_messages"])
        lines.append(
            f"damage    {d['bad_chunks']} of {d['chunks']} chunks skipped ({lost} messages), "
            f"{d['skipped_records']} records skipped, {d['tail_lost_bytes']} tail bytes lost"
        )
    for name, meta in info["metadata"].items():
        lines.append(f"metadata  {name}: " + ", ".join(f"{k}={v}" for k, v in meta.items()))
    head = ("channel", "schema", "count", "start s", "end s", "rate Hz", "out of order", "sha256")
    rows = [head]
    for topic, c in info["channels"].items():
        rows.append(
            (
                topic,
                c["schema"] or "(none)",
                str(c["count"]),
                f"{c['start_ns'] / 1e9:.3f}",
                f"{c['end_ns'] / 1e9:.3f}",
                f"{c['rate_hz']:.2f}",
                str(info["out_of_order"].get(topic, 0)),
                c["sha256"][:16],
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    right = {2, 3, 4, 5, 6}
    lines.append("")
    for r in rows:
        cells = [r[i].rjust(widths[i]) if i in right else r[i].ljust(widths[i]) for i in range(len(head))]
        lines.append("  ".join(cells).rstrip())
    if not info["channels"]:
        lines.append("(no channels)")
    for w in info["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, metavar="REC.mcap", help="the MCAP recording")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    info = summarize(args.recording, progress=True)
    if args.json:
        print(json.dumps(info))
    else:
        print(format_table(info))
    return 0
