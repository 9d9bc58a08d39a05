"""Live and realtime modes: bounded queues with block / drop-oldest / latest, pacing, stop, errors."""

from __future__ import annotations

import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_scheduler import REG, Log, make_recording

from mlrecon.io.mcap_io import Recorder, read
from mlrecon.runtime.channels import recording_channels
from mlrecon.runtime.messages import Scalar
from mlrecon.runtime.scheduler import Scheduler, SetupFailed, StageFailed
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Stage, StageConfigError
from mlrecon.runtime.validate import Graph, load


def graph(tmp_path: Path, text: str, rec: Path | None = None) -> Graph:
    p = tmp_path / "g.yaml"
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return load(p, [], recording_channels(rec) if rec else {}, REG)


SLOW = """
stages:
  - name: src
    uses: source.synthetic
    outputs: {{value: /v}}
    params: {{rate_hz: 100, duration_s: 0.3, images: false}}
  - name: slow
    uses: util.slow
    inputs: {{in: /v}}
    outputs: {{out: /slow}}
    params: {{delay_s: 0.03}}
    policy: {{in: {policy}}}
    queue: {{in: 2}}
"""


def live(g: Graph, out: Path | None = None, **kw: Any) -> Any:
    rec = Recorder(out) if out is not None else None
    try:
        return Scheduler(g, recorder=rec, mode="live", stats_interval_s=0.1, **kw).run()
    finally:
        if rec is not None:
            rec.close()


def test_drop_oldest_bounds_the_queue_and_counts(tmp_path: Path) -> None:
    res = live(graph(tmp_path, SLOW.format(policy="drop-oldest")), tmp_path / "o.mcap")
    slow = res.stats[1]
    assert slow["messages_in"] + slow["drops"] == 30  # every message either processed or dropped
    assert slow["drops"] >= 10 and slow["messages_in"] >= 5
    values = [p.value for tp, _t, p in read(tmp_path / "o.mcap") if tp == "/slow"]
    times = [t for tp, t, _p in read(tmp_path / "o.mcap") if tp == "/slow"]
    assert len(values) == slow["messages_out"] and times == sorted(times)


def test_latest_keeps_only_the_newest(tmp_path: Path) -> None:
    res = live(graph(tmp_path, SLOW.format(policy="latest")))
    slow = res.stats[1]
    assert slow["messages_in"] + slow["drops"] == 30 and slow["drops"] >= 10


def test_block_drops_nothing(tmp_path: Path) -> None:
    t0 = time.monotonic()
    res = live(graph(tmp_path, SLOW.format(policy="block")))
    slow = res.stats[1]
    assert slow["messages_in"] == 30 and slow["drops"] == 0
    assert time.monotonic() - t0 >= 30 * 0.03 * 0.9  # back-pressure: the slow stage sets the pace
    assert slow["latency_p50_s"] >= 0.025


def test_realtime_paces_by_recorded_time(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=13, rate_hz=30.0)  # 0.4 s of message time
    g = graph(
        tmp_path,
        "stages:\n  - {name: p, uses: util.passthrough, inputs: {in: /x}, outputs: {out: /y}}\n",
        rec,
    )
    t0 = time.monotonic()
    res = Scheduler(g, input_path=rec, mode="realtime").run()
    wall = time.monotonic() - t0
    assert 0.35 <= wall < 5.0
    assert res.stats[0]["messages_in"] == 13 and res.stats[0]["drops"] == 0


def test_live_stop_from_another_thread(tmp_path: Path) -> None:
    text = SLOW.format(policy="latest").replace("duration_s: 0.3", "duration_s: 0")
    sched = Scheduler(graph(tmp_path, text), mode="live")
    threading.Timer(0.3, sched.stop).start()
    t0 = time.monotonic()
    res = sched.run()
    assert res.stopped == "interrupted" and time.monotonic() - t0 < 3.0
    assert res.stats[0]["messages_out"] > 10


def test_live_duration_limit_then_finish(tmp_path: Path) -> None:
    text = """
    stages:
      - name: src
        uses: source.synthetic
        outputs: {value: /v}
        params: {rate_hz: 50, duration_s: 0, images: false}
      - {name: total, uses: t.total, inputs: {x: /v}, outputs: {sum: /sum}}
    """
    res = Scheduler(graph(tmp_path, text), mode="live", duration_s=0.3).run()
    assert res.stopped is None and res.error is None
    total = res.stats[1]
    assert total["messages_out"] == 1 and 5 <= total["messages_in"] <= 30


def test_live_stage_failure_stops_the_run(tmp_path: Path) -> None:
    text = """
    stages:
      - name: src
        uses: source.synthetic
        outputs: {value: /v}
        params: {rate_hz: 100, duration_s: 0, images: false}
      - {name: boom, uses: util.fault, inputs: {in: /v}, params: {every: 5}}
    """
    t0 = time.monotonic()
    res = Scheduler(graph(tmp_path, text), mode="live").run()
    assert isinstance(res.error, StageFailed) and "'boom'" in str(res.error) and "/v" in str(res.error)
    assert time.monotonic() - t0 < 3.0


def test_live_feedback_port(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=5, rate_hz=100.0)
    text = """
    stages:
      - {name: log, uses: t.log, inputs: {a: /x, fb: /back}, outputs: {out: /fwd}}
      - {name: echo, uses: t.echo, inputs: {x: /fwd}, outputs: {y: /back}}
    """
    Log.seen = []
    res = Scheduler(graph(tmp_path, text, rec), input_path=rec, mode="realtime").run()
    assert res.error is None
    assert sorted(v for _n, port, _t, v in Log.seen if port == "fb") == [
        10000.0,
        10010.0,
        10020.0,
        10030.0,
        10040.0,
    ]


class Stalling(Stage):
    """A device that stops delivering for a while (the sleep stands for a blocked driver)."""

    outputs = {"v": OutputPort(Scalar)}

    def generate(self) -> Iterator[Out]:
        for i in range(3):
            yield Out("v", i * 10_000_000, Scalar(float(i)))
        time.sleep(0.6)
        yield Out("v", 30_000_000, Scalar(3.0))


def test_a_stream_that_stops_is_reported(tmp_path: Path) -> None:
    text = (
        "stages:\n  - {name: dev, uses: t.stall, outputs: {v: /v}}\n"
        "  - {name: p, uses: util.passthrough, inputs: {in: /v}, outputs: {out: /w}}\n"
    )
    p = tmp_path / "g.yaml"
    p.write_text(text)
    g = load(p, [], {}, {**REG, "t.stall": Stalling})
    res = Scheduler(g, mode="live", stall_s=0.2).run()
    assert res.error is None and res.stats[1]["messages_in"] == 4
    assert any("source 'dev' has delivered nothing for 0.2 s" in w for w in res.warnings), res.warnings
    assert any("source 'dev' resumed after" in w for w in res.warnings), res.warnings


def test_live_restart_whose_setup_fails_ends_the_run(tmp_path: Path) -> None:
    class FailsOnRestart(Stage):
        """Raises on its 2nd message; its setup fails from the second instance on."""

        inputs = {"x": InputPort(Scalar)}
        created = 0

        def setup(self) -> None:
            FailsOnRestart.created += 1
            if FailsOnRestart.created > 1:
                raise StageConfigError("no second chance")
            self.n = 0

        def process(self, port: str, log_time_ns: int, payload: Any) -> list[Out]:
            self.n += 1
            if self.n == 2:
                raise RuntimeError("boom")
            return []

    text = (
        "stages:\n  - {name: src, uses: source.synthetic, outputs: {value: /v},"
        " params: {rate_hz: 50, duration_s: 0, images: false}}\n"
        "  - {name: f, uses: t.frestart, inputs: {x: /v}, on_error: restart}\n"
    )
    p = tmp_path / "g.yaml"
    p.write_text(text)
    g = load(p, [], {}, {**REG, "t.frestart": FailsOnRestart})
    t0 = time.monotonic()
    with pytest.raises(SetupFailed, match="no second chance"):
        Scheduler(g, mode="live").run()
    assert time.monotonic() - t0 < 5.0
