"""Streaming MCAP replay: resident memory and throughput over a generated file of a few hundred MB.

Writes ``-o mb=N`` MB (default 400, ``--quick`` 60) of 640x480 mono8 frames (noise, so the bytes are real
and barely compress) plus 30 Hz poses with :class:`mlrecon.io.mcap_io.Recorder`, then reads every message:

* ``ours``: :func:`mlrecon.io.mcap_io.read_raw` through the summary (the normal path, CRCs checked);
* ``ours_no_crc``: the same without chunk CRC checks (what the baseline does);
* ``recovered``: the same file with its summary cut off (the crash-recovery scan, two passes);
* ``mcap_lib``: the ``mcap`` package's ``SeekingReader.iter_messages(log_time_order=True)`` (baseline).

For each: seconds, MB/s and the growth of resident memory over the pre-read level (sampled every 32
messages); the indexed readers run twice in opposite orders (best time, worst memory kept). Ratios are
throughput ours / baseline from the same run. Streaming means growth stays at a few chunks
(tens of MB) while the file is hundreds of MB.
"""

from __future__ import annotations

import os
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import psutil
from mcap.reader import make_reader

from mlrecon.io.mcap_io import Recorder, read_raw
from mlrecon.io.mcap_recover import McapSource, RecordingWarning
from mlrecon.runtime import messages as m

FRAME = (480, 640)


def generate(path: Path, mb: int, seed: int = 0) -> int:
    """Write about ``mb`` MB of frames and poses; returns the message count."""
    rng = np.random.default_rng(seed)
    frame_bytes = FRAME[0] * FRAME[1]
    frames = max(1, mb * 1_000_000 // frame_bytes)
    pool = [rng.integers(0, 256, FRAME, dtype=np.uint8) for _ in range(8)]
    n = 0
    with Recorder(path, compression="lz4", flush_interval_s=None) as rec:
        for i in range(frames):
            t = i * 33_333_333
            img = pool[i % len(pool)].copy()
            img[0, :8] = np.frombuffer(i.to_bytes(8, "little"), np.uint8)  # every frame distinct
            rec.write("/us/image", t, m.Image(img, "mono8", "image"))
            rec.write("/probe/pose/tracked", t, m.Pose(np.eye(4)))
            n += 2
    return n


def _measure(label: str, it: Callable[[], Iterator[Any]], size: int) -> dict[str, Any]:
    proc = psutil.Process()
    base = proc.memory_info().rss
    peak = base
    t0 = time.perf_counter()
    n = 0
    for _ in it():
        n += 1
        if n % 32 == 0:
            peak = max(peak, proc.memory_info().rss)
    dt = time.perf_counter() - t0
    peak = max(peak, proc.memory_info().rss)
    return {
        "reader": label,
        "messages": n,
        "seconds": round(dt, 3),
        "mb_per_s": round(size / 1e6 / dt, 1),
        "rss_growth_mb": round((peak - base) / 1e6, 1),
    }


def _mcap_lib(path: Path) -> Iterator[Any]:
    with open(path, "rb") as f:
        yield from make_reader(f).iter_messages(log_time_order=True)


def run(options: dict[str, Any]) -> dict[str, Any]:
    mb = int(options.get("mb", 60 if options.get("quick") else 400))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "big.mcap"
        t0 = time.perf_counter()
        written = generate(path, mb)
        write_s = time.perf_counter() - t0
        size = path.stat().st_size
        readers: dict[str, tuple[str, Callable[[], Iterator[Any]]]] = {
            "ours": ("mlrecon read_raw (indexed, chunk CRCs checked)", lambda: read_raw(path)),
            "ours_no_crc": (
                "mlrecon McapSource (indexed, CRCs not checked, as the baseline)",
                lambda: McapSource(path, validate_crcs=False).messages(),
            ),
            "mcap_lib": ("mcap SeekingReader (baseline)", lambda: _mcap_lib(path)),
        }
        # Two rounds in opposite orders; the best time and the worst memory growth of each are kept.
        runs: dict[str, list[dict[str, Any]]] = {k: [] for k in readers}
        for order in (list(readers), list(reversed(readers))):
            for key in order:
                label, fn = readers[key]
                runs[key].append(_measure(label, fn, size))
        best = {
            k: {**min(v, key=lambda r: r["seconds"]), "rss_growth_mb": max(r["rss_growth_mb"] for r in v)}
            for k, v in runs.items()
        }
        ours, lib = best["ours"], best["mcap_lib"]
        # the crash case: cut the summary and footer off (the last chunk stays complete)
        with open(path, "r+b") as f:
            f.truncate(size - 200)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RecordingWarning)
            rec = _measure("mlrecon read_raw (recovered, no summary)", lambda: read_raw(path), size)
        os.unlink(path)
    return {
        "file_mb": round(size / 1e6, 1),
        "messages_written": written,
        "write_mb_per_s": round(size / 1e6 / write_s, 1),
        "ours": ours,
        "ours_no_crc": best["ours_no_crc"],
        "recovered": rec,
        "mcap_lib": lib,
        "throughput_ratio_ours_vs_mcap_lib": round(lib["seconds"] / ours["seconds"], 2),
        "throughput_ratio_ours_no_crc_vs_mcap_lib": round(lib["seconds"] / best["ours_no_crc"]["seconds"], 2),
        "throughput_ratio_recovered_vs_mcap_lib": round(lib["seconds"] / rec["seconds"], 2),
        # streaming: growth bounded by a constant (the current and the read-ahead chunk, compressed and not,
        # and the reader thread's allocator cache: ~21 MB at 60 MB and at 400 MB), not by the file size
        "streams": max(ours["rss_growth_mb"], rec["rss_growth_mb"]) < max(0.25 * size / 1e6, 32.0),
        "all_messages_read": ours["messages"] == written == lib["messages"] and rec["messages"] == written,
    }
