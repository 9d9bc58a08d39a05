"""Runtime overhead: an 8-stage passthrough chain and 640x480 RGB-D frame replay, each against a plain loop.

(a) ``chain``: N small Scalar messages replayed from an MCAP file through 8 ``util.passthrough`` stages (no
recording) vs a plain loop that reads the same file: per-message-per-stage overhead in us (passthrough is
opaque, so neither side decodes: the difference is the scheduling itself).
(b) ``frames``: 640x480 rgb8 + 32FC1 depth frame pairs replayed -> passthrough -> recorded, vs a plain loop
that reads, decodes and writes the same file (and vs the raw-copy floor: read bytes, write bytes): frame
pairs per second and their ratio, in wall time and in CPU time of this process (steadier on a shared
machine; it counts every thread: the Recorder compresses and the reader decompresses on threads of their
own). (c) ``stream`` (option ``stream_gb``, 0 = skip): replay of a multi-GB recording through one
passthrough, resident memory sampled. Options: ``n`` (chain messages), ``frames``, ``compression``
(zstd | lz4 | none for the recordings), ``level`` (zstd level, default the Recorder's), ``stream_gb``,
``tmp`` (folder for the recordings; default /dev/shm where it has room, see :func:`_tmp_root`). The
result also carries the 1-minute load average, the CPU count and ``tmp_dir``: wall-time rates on a
shared machine need them.
"""

from __future__ import annotations

import os
import tempfile
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.io.mcap_io import DEFAULT_ZSTD_LEVEL, Recorder, read_raw
from mlrecon.runtime import messages
from mlrecon.runtime.channels import recording_channels
from mlrecon.runtime.messages import Image, Scalar
from mlrecon.runtime.scheduler import Scheduler
from mlrecon.runtime.validate import load

GOAL_US = 30.0
GOAL_FPS = 300.0


def _graph(folder: Path, text: str, rec: Path) -> Any:
    p = folder / "g.yaml"
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return load(p, [], recording_channels(rec))


def _chain(folder: Path, n: int, compression: str) -> dict[str, Any]:
    src = folder / "scalars.mcap"
    with Recorder(src, compression=compression) as rec:
        for i in range(n):
            rec.write("/x", i * 1_000_000, Scalar(float(i), "x"))
    stages = "stages:\n"
    for k in range(8):
        wiring = f"inputs: {{in: /c{k}}}, outputs: {{out: /c{k + 1}}}"
        stages += f"  - {{name: p{k}, uses: util.passthrough, {wiring}}}\n"
    g = _graph(folder, stages.replace("/c0", "/x"), src)

    def plain() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        count = 0
        for _topic, _schema, _t, _data in read_raw(src, ["/x"]):
            count += 1
        assert count == n
        return time.perf_counter() - t0, time.process_time() - c0

    def ours() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        res = Scheduler(g, input_path=src).run()
        assert res.stats[-1]["messages_out"] == n, res.stats
        return time.perf_counter() - t0, time.process_time() - c0

    rounds = [(plain(), ours()) for _ in range(3)]
    base, mine = min(r[0][0] for r in rounds), min(r[1][0] for r in rounds)
    base_cpu, mine_cpu = min(r[0][1] for r in rounds), min(r[1][1] for r in rounds)
    overhead_us = (mine - base) / (n * 8) * 1e6
    return {
        "messages": n,
        "stages": 8,
        "plain_s": base,
        "runtime_s": mine,
        "ratio_runtime_vs_plain": mine / base,
        "overhead_us_per_message_per_stage": overhead_us,
        "cpu_plain_s": base_cpu,
        "cpu_runtime_s": mine_cpu,
        "cpu_overhead_us_per_message_per_stage": (mine_cpu - base_cpu) / (n * 8) * 1e6,
        "goal_us": GOAL_US,
        "meets_goal": overhead_us < GOAL_US,
    }


def _frames(folder: Path, n: int, compression: str, level: int) -> dict[str, Any]:
    src = folder / "frames.mcap"
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640]
    with Recorder(src, compression=compression, level=level) as rec:
        for i in range(n):
            t = int(round(i * 1e9 / 30))
            base = ((xx + 3 * i) % 256).astype(np.uint8)
            color = np.stack([base, (yy % 256).astype(np.uint8), base[::-1]], axis=-1)
            color = color + rng.integers(0, 8, color.shape, dtype=np.uint8)
            depth = (0.5 + 0.3 * np.sin(xx / 50.0 + i / 10) + rng.normal(0, 0.002, xx.shape)).astype(
                np.float32
            )
            depth[::17, ::13] = 0.0
            rec.write("/camera/color", t, Image(color, "rgb8", "camera"))
            rec.write("/camera/depth", t, Image(depth, "32FC1", "camera"))
    text = """
    record: [/out/color, /out/depth]
    stages:
      - {name: pc, uses: util.passthrough, inputs: {in: /camera/color}, outputs: {out: /out/color}}
      - {name: pd, uses: util.passthrough, inputs: {in: /camera/depth}, outputs: {out: /out/depth}}
    """
    g = _graph(folder, text, src)
    out = folder / "frames.out.mcap"

    def plain_decode_encode() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        with Recorder(out, compression=compression, level=level) as rec:
            for topic, schema, t, data in read_raw(src):
                rec.write("/out/" + topic.rsplit("/", 1)[1], t, messages.decode(schema, data))
        return time.perf_counter() - t0, time.process_time() - c0

    def plain_copy() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        with Recorder(out, compression=compression, level=level) as rec:
            for topic, schema, t, data in read_raw(src):
                rec.write_encoded("/out/" + topic.rsplit("/", 1)[1], t, schema, data)
        return time.perf_counter() - t0, time.process_time() - c0

    def ours() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        with Recorder(out, compression=compression, level=level) as rec:
            res = Scheduler(g, input_path=src, recorder=rec).run()
        assert res.stats[0]["messages_out"] == n and res.error is None
        return time.perf_counter() - t0, time.process_time() - c0

    # interleaved rounds, best of each: the machine is shared, and the load drifts between runs
    rounds = [(plain_decode_encode(), plain_copy(), ours()) for _ in range(3)]
    t_plain, t_copy, t_ours = (min(r[i][0] for r in rounds) for i in range(3))
    c_plain, c_copy, c_ours = (min(r[i][1] for r in rounds) for i in range(3))
    fps = n / t_ours
    return {
        "frame_pairs": n,
        "size": "640x480 rgb8 + 32FC1",
        "compression": compression,
        "zstd_level": level if compression == "zstd" else None,
        "input_mb": src.stat().st_size / 1e6,
        "runtime_pairs_per_s": fps,
        "plain_decode_encode_pairs_per_s": n / t_plain,
        "plain_copy_pairs_per_s": n / t_copy,
        "ratio_runtime_vs_plain_decode_encode": fps / (n / t_plain),
        "ratio_runtime_vs_plain_copy": fps / (n / t_copy),
        "cpu_runtime_pairs_per_s": n / c_ours,
        "cpu_plain_decode_encode_pairs_per_s": n / c_plain,
        "cpu_plain_copy_pairs_per_s": n / c_copy,
        "cpu_runtime_ms_per_pair": c_ours / n * 1e3,
        "load_avg_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
        "goal_pairs_per_s": GOAL_FPS,
        "meets_goal": fps >= GOAL_FPS,
    }


def _stream(folder: Path, gb: float) -> dict[str, Any]:
    import psutil

    src = folder / "big.mcap"
    frame = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    n = int(gb * 1e9 / frame.nbytes)
    with Recorder(src, compression="none") as rec:
        for i in range(n):
            rec.write("/camera/color", i * 33_333_333, Image(frame, "rgb8", "camera"))
    g = _graph(
        folder,
        "stages:\n  - {name: p, uses: util.passthrough, inputs: {in: /camera/color}, outputs: {out: /o}}\n",
        src,
    )
    proc = psutil.Process()
    peak = [proc.memory_info().rss]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.2):
            peak.append(proc.memory_info().rss)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    res = Scheduler(g, input_path=src).run()
    wall = time.perf_counter() - t0
    done.set()
    th.join()
    assert res.stats[0]["messages_in"] == n
    return {
        "recording_gb": src.stat().st_size / 1e9,
        "frames": n,
        "wall_s": wall,
        "rss_start_mb": peak[0] / 1e6,
        "rss_peak_mb": max(peak) / 1e6,
        "goal_rss_mb": 1000.0,
        "meets_goal": max(peak) < 1e9,
    }


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick"))
    n = int(options.get("n", 10_000 if quick else 100_000))
    frames = int(options.get("frames", 60 if quick else 300))
    compression = str(options.get("compression", "zstd"))
    level = int(options.get("level", DEFAULT_ZSTD_LEVEL))
    stream_gb = float(options.get("stream_gb", 0))
    tmp_root = _tmp_root(options.get("tmp"), frames, stream_gb)
    with tempfile.TemporaryDirectory(prefix="mlrecon-bench-", dir=tmp_root) as tmp:
        folder = Path(tmp)
        out: dict[str, Any] = {
            "chain": _chain(folder, n, compression),
            "frames": _frames(folder, frames, compression, level),
        }
        if stream_gb > 0:
            out["stream"] = _stream(folder, stream_gb)
    out["tmp_dir"] = tmp_root or tempfile.gettempdir()
    return out


def _tmp_root(option: Any, frames: int, stream_gb: float) -> str | None:
    """Folder for the benchmark's recordings: ``-o tmp=DIR``, else /dev/shm (tmpfs) when it has room.

    The frames part writes ~2.2 MB a pair per round (about 6 GB for the full run): on a disk the kernel's
    write-back throttling, not the runtime, then sets the wall-clock rate. A memory-backed folder measures
    the runtime; ``-o tmp=/tmp`` (or any disk folder) measures it with the disk.
    """
    if option:
        return str(option)
    shm = Path("/dev/shm")
    need = 3 * frames * 2_200_000 + 200_000_000 + int(stream_gb * 1e9)
    try:
        if stream_gb <= 0 and shm.is_dir() and os.statvfs(shm).f_bavail * os.statvfs(shm).f_frsize > 2 * need:
            return str(shm)
    except OSError:
        pass
    return None
