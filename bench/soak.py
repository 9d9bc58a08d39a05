"""Soak: a live run with deliberately slow stages fed at 30 Hz; resident memory must stay flat.

A ``source.synthetic`` stage generates RGB-D frames at 30 Hz (wall-paced, live mode); two ``util.slow``
stages that take ``delay_s`` per frame read the colour stream, one with a ``drop-oldest`` queue and one with
``latest``, and a passthrough copies the depth stream. Resident memory (RSS) is sampled each second with
psutil. Reported: the median RSS of the first minute (the first third for runs under 3 minutes), the median
of the last 10 samples, their ratio (goal <= 1.10), drops per stage. Options: ``minutes`` (default 10; quick
= 1), ``width``, ``height``, ``delay_s`` (default 0.1), ``record`` (1 = record every channel to a temporary
MCAP file, deleted afterwards; default 0 records only the Scalar channel and the stats).
"""

from __future__ import annotations

import statistics
import tempfile
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import psutil

from mlrecon.io.mcap_io import Recorder
from mlrecon.runtime.scheduler import Scheduler
from mlrecon.runtime.validate import load

GRAPH = """
record: {record}
stages:
  - name: camera
    uses: source.synthetic
    outputs: {{color: /camera/color, depth: /camera/depth, value: /camera/value}}
    params: {{rate_hz: 30, duration_s: 0, width: {width}, height: {height}}}
  - name: slow_drop_oldest
    uses: util.slow
    inputs: {{in: /camera/color}}
    outputs: {{out: /slow/drop_oldest}}
    params: {{delay_s: {delay}}}
    policy: {{in: drop-oldest}}
    queue: {{in: 4}}
  - name: slow_latest
    uses: util.slow
    inputs: {{in: /camera/color}}
    outputs: {{out: /slow/latest}}
    params: {{delay_s: {delay}}}
    policy: {{in: latest}}
  - name: depth_copy
    uses: util.passthrough
    inputs: {{in: /camera/depth}}
    outputs: {{out: /depth/copy}}
"""


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick"))
    minutes = float(options.get("minutes", 1 if quick else 10))
    width = int(options.get("width", 320))
    height = int(options.get("height", 240))
    delay = float(options.get("delay_s", 0.1))
    record_all = str(options.get("record", "0")) == "1"
    seconds = minutes * 60.0
    proc = psutil.Process()
    samples: list[tuple[float, int]] = []
    with tempfile.TemporaryDirectory(prefix="mlrecon-soak-") as tmp:
        folder = Path(tmp)
        gpath = folder / "soak.yaml"
        record = "all" if record_all else "[/camera/value, /runtime/stats]"
        gpath.write_text(
            textwrap.dedent(GRAPH.format(record=record, width=width, height=height, delay=delay))
        )
        graph = load(gpath, [], {})
        out = folder / "soak.mcap"
        done = threading.Event()
        t0 = time.monotonic()

        def sample() -> None:
            while not done.wait(1.0):
                samples.append((time.monotonic() - t0, proc.memory_info().rss))

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        with Recorder(out) as rec:
            result = Scheduler(graph, recorder=rec, mode="live", duration_s=seconds).run()
        done.set()
        th.join()
        out_mb = out.stat().st_size / 1e6
    window = 60.0 if seconds >= 180 else seconds / 3
    first = [r for t, r in samples if t <= window] or [samples[0][1]]
    last = [r for _t, r in samples[-10:]]
    first_mb = statistics.median(first) / 1e6
    last_mb = statistics.median(last) / 1e6
    ratio = last_mb / first_mb
    stats = {s["stage"]: s for s in result.stats}
    return {
        "minutes": minutes,
        "frame_size": f"{width}x{height}",
        "rate_hz": 30,
        "slow_delay_s": delay,
        "samples": len(samples),
        "rss_first_window_mb": first_mb,
        "first_window_s": window,
        "rss_last_mb": last_mb,
        "rss_max_mb": max(r for _t, r in samples) / 1e6,
        "ratio_last_vs_first": ratio,
        "goal_ratio": 1.10,
        "meets_goal": ratio <= 1.10,
        "frames_generated": stats["camera"]["messages_out"] // 3,
        "drops": {k: v["drops"] for k, v in stats.items()},
        "processed": {k: v["messages_in"] for k, v in stats.items()},
        "latency_p99_s": {k: v["latency_p99_s"] for k, v in stats.items()},
        "recorded_mb": out_mb,
        "error": str(result.error) if result.error else None,
    }
