"""Replay scheduler: determinism, ordering, cadence, feedback ports, finish, rng, on_error policies."""

from __future__ import annotations

import hashlib
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mlrecon.io.mcap_io import Recorder, read, read_raw
from mlrecon.runtime.channels import recording_channels
from mlrecon.runtime.messages import Image, Scalar, StageStats
from mlrecon.runtime.scheduler import STATS_CHANNEL, Cadence, Scheduler, SetupFailed, StageFailed, stage_seed
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage, registry
from mlrecon.runtime.validate import Graph, load

S = 1_000_000_000


class Log(Stage):
    """Remembers what it got (class-level, for the test) and emits a Scalar per message."""

    inputs = {"a": InputPort(Scalar, optional=True), "fb": InputPort(Scalar, feedback=True, optional=True)}
    outputs = {"out": OutputPort(Scalar)}
    seen: list[tuple[str, str, int, float]] = []

    def process(self, port: str, log_time_ns: int, payload: Any) -> list[Out]:
        Log.seen.append((self.name, port, log_time_ns, payload.value))
        if port == "fb":
            return []
        return [Out("out", log_time_ns, Scalar(payload.value + 1000))]


class Echo(Stage):
    """Feeds back: on every message emits value * 10 at the same time."""

    inputs = {"x": InputPort(Scalar)}
    outputs = {"y": OutputPort(Scalar)}

    def process(self, port: str, log_time_ns: int, payload: Any) -> list[Out]:
        return [Out("y", log_time_ns, Scalar(payload.value * 10))]


class Total(Stage):
    """Sums its input and emits the sum once, at finish, at the last log time."""

    inputs = {"x": InputPort(Scalar)}
    outputs = {"sum": OutputPort(Scalar)}

    def setup(self) -> None:
        self.total, self.last = 0.0, 0

    def process(self, port: str, log_time_ns: int, payload: Any) -> list[Out]:
        self.total += payload.value
        self.last = log_time_ns
        return []

    def finish(self) -> list[Out]:
        return [Out("sum", self.last, Scalar(self.total))]


class Noise(Stage):
    """Emits a draw of context.rng per message."""

    inputs = {"x": InputPort(Scalar)}
    outputs = {"y": OutputPort(Scalar)}

    def process(self, port: str, log_time_ns: int, payload: Any) -> list[Out]:
        return [Out("y", log_time_ns, Scalar(float(self.context.rng.random())))]


class BadOut(Stage):
    """Emits the wrong payload type."""

    inputs = {"x": InputPort(Scalar)}
    outputs = {"y": OutputPort(Scalar)}
    params = {"n": Param(int, 1)}

    def process(self, port: str, log_time_ns: int, payload: Any) -> list[Out]:
        return [Out("y", log_time_ns, Image(np.zeros((2, 2), np.uint8)))]


REG = {**registry(), "t.log": Log, "t.echo": Echo, "t.total": Total, "t.noise": Noise, "t.badout": BadOut}


def make_recording(path: Path, n: int = 50, rate_hz: float = 30.0) -> Path:
    """/x: Scalar i at i/rate; /img: a small mono8 image every other frame; /other: a Scalar no one reads."""
    with Recorder(path) as rec:
        for i in range(n):
            t = int(round(i * S / rate_hz))
            rec.write("/x", t, Scalar(float(i), "x"))
            if i % 2 == 0:
                rec.write("/img", t, Image(np.full((4, 6), i, np.uint8), "mono8"))
            rec.write("/other", t, Scalar(-float(i)))
    return path


def graph(tmp_path: Path, text: str, rec: Path | None = None, sets: tuple[str, ...] = ()) -> Graph:
    p = tmp_path / "g.yaml"
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return load(p, list(sets), recording_channels(rec) if rec else {}, REG)


def run(g: Graph, rec: Path | None, out: Path | None = None, **kw: Any) -> Any:
    recorder = Recorder(out) if out is not None else None
    try:
        return Scheduler(g, input_path=rec, recorder=recorder, **kw).run()
    finally:
        if recorder is not None:
            recorder.close()


def digests(path: Path) -> dict[str, str]:
    """sha256 over each channel's payload bytes in log-time order (wall-time stats excluded)."""
    h: dict[str, Any] = {}
    for topic, _schema, _t, data in read_raw(path):
        if topic != STATS_CHANNEL:
            h.setdefault(topic, hashlib.sha256()).update(data)
    return {k: v.hexdigest() for k, v in sorted(h.items())}


CHAIN = """
seed: 7
stages:
  - name: cam
    uses: source.synthetic
    outputs: {color: /camera/color, value: /v}
    params: {rate_hz: 25, duration_s: 1.0, width: 8, height: 6}
  - name: p1
    uses: util.passthrough
    inputs: {in: /x}
    outputs: {out: /x1}
  - name: p2
    uses: util.passthrough
    inputs: {in: /img}
    outputs: {out: /img2}
  - name: noise
    uses: t.noise
    inputs: {x: /x1}
    outputs: {y: /noise}
  - name: f
    uses: util.fault
    inputs: {in: /v}
    outputs: {count: /count}
    on_error: skip
"""


def test_replay_is_deterministic(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap")
    g = graph(tmp_path, CHAIN, rec)
    run(g, rec, tmp_path / "a.mcap")
    run(graph(tmp_path, CHAIN, rec), rec, tmp_path / "b.mcap")
    da, db = digests(tmp_path / "a.mcap"), digests(tmp_path / "b.mcap")
    assert da == db
    assert set(da) == {"/x", "/img", "/other", "/x1", "/img2", "/noise", "/camera/color", "/v", "/count"}
    # a different seed changes the random channels and only those
    run(graph(tmp_path, CHAIN, rec, ("seed=8",)), rec, tmp_path / "c.mcap")
    dc = digests(tmp_path / "c.mcap")
    assert {k for k in da if da[k] != dc[k]} == {"/noise", "/camera/color", "/v"}
    # passed-through recorded messages keep their bytes
    a = {t: d for topic, _s, t, d in read_raw(tmp_path / "a.mcap") if topic == "/img2"}
    b = {t: d for topic, _s, t, d in read_raw(rec) if topic == "/img"}
    assert a == b


def test_merge_order_and_stats_channel(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=10)
    res = run(graph(tmp_path, CHAIN, rec), rec, tmp_path / "o.mcap")
    times = [t for topic, t, _p in read(tmp_path / "o.mcap") if topic != STATS_CHANNEL]
    assert times == sorted(times)
    stats = [p for topic, _t, p in read(tmp_path / "o.mcap") if topic == STATS_CHANNEL]
    assert {s.stage for s in stats} == {"cam", "p1", "p2", "noise", "f"} and all(
        isinstance(s, StageStats) for s in stats
    )
    by = {s["stage"]: s for s in res.stats}
    assert by["p1"]["messages_in"] == 10 and by["p2"]["messages_in"] == 5 and by["cam"]["messages_out"] == 75
    assert by["f"]["errors"] == 25 // 3 and by["f"]["messages_out"] == 25 - 25 // 3
    assert res.error is None and res.stopped is None


def test_record_list_limits_channels(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=10)
    g = graph(tmp_path, "record: [/x1, /other]\n" + CHAIN, rec)
    assert "/other" in g.from_recording and "/x" in g.from_recording and "/img" in g.from_recording
    run(g, rec, tmp_path / "o.mcap")
    assert set(digests(tmp_path / "o.mcap")) == {"/x1", "/other"}


def test_stage_output_shadows_recorded_channel(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=6)
    text = "stages:\n  - {name: p, uses: util.passthrough, inputs: {in: /x}, outputs: {out: /other}}\n"
    g = graph(tmp_path, text, rec)
    assert "/other" not in g.from_recording
    run(g, rec, tmp_path / "o.mcap")
    other = [p.value for topic, _t, p in read(tmp_path / "o.mcap") if topic == "/other"]
    assert other == [float(i) for i in range(6)]


def test_cadence_in_message_time() -> None:
    c = Cadence(3.0)
    times = [int(round(i * S / 30)) for i in range(91)]  # 30 Hz for 3 s
    taken = [t for t in times if c.take(t)]
    assert len(taken) == 10  # ticks at 0, 1/3, 2/3, ... 3 s
    ticks = [int(round(k * S / 3)) for k in range(10)]
    assert all(t >= tick and t - tick < S / 30 for t, tick in zip(taken, ticks, strict=True))


def test_cadence_port_override_in_graph(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=90)
    text = (
        "stages:\n  - {name: p, uses: util.passthrough, inputs: {in: /x}, outputs: {out: /y},"
        " cadence: {in: 3}}\n"
    )
    res = run(graph(tmp_path, text, rec), rec, tmp_path / "o.mcap")
    ys = [p.value for topic, _t, p in read(tmp_path / "o.mcap") if topic == "/y"]
    assert ys == [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0]
    assert res.stats[0]["cadence_skipped"] == 81


def test_feedback_port_reaches_stage_after_same_time_messages(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=3)
    text = """
    stages:
      - {name: log, uses: t.log, inputs: {a: /x, fb: /back}, outputs: {out: /fwd}}
      - {name: echo, uses: t.echo, inputs: {x: /fwd}, outputs: {y: /back}}
    """
    Log.seen = []
    run(graph(tmp_path, text, rec), rec)
    t1, t2 = int(round(S / 30)), int(round(2 * S / 30))
    assert Log.seen == [
        ("log", "a", 0, 0.0),
        ("log", "fb", 0, 10000.0),
        ("log", "a", t1, 1.0),
        ("log", "fb", t1, 10010.0),
        ("log", "a", t2, 2.0),
        ("log", "fb", t2, 10020.0),
    ]


def test_finish_in_topological_order_and_delivered(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=5)
    text = """
    stages:
      - {name: total2, uses: t.total, inputs: {x: /s1}, outputs: {sum: /s2}}
      - {name: total1, uses: t.total, inputs: {x: /x}, outputs: {sum: /s1}}
    """
    run(graph(tmp_path, text, rec), rec, tmp_path / "o.mcap")
    got = {topic: (t, p.value) for topic, t, p in read(tmp_path / "o.mcap") if topic in ("/s1", "/s2")}
    t4 = int(round(4 * S / 30))
    assert got == {"/s1": (t4, 10.0), "/s2": (t4, 10.0)}


def test_rng_seeded_by_graph_seed_and_stage_name() -> None:
    assert stage_seed(1, "a") == stage_seed(1, "a") != stage_seed(1, "b")
    a = np.random.default_rng(stage_seed(1, "a")).random(3)
    assert np.array_equal(a, np.random.default_rng(stage_seed(1, "a")).random(3))


def test_on_error_stop_names_stage_channel_time(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=10)
    text = (
        "stages:\n  - {name: boom, uses: util.fault, inputs: {in: /x}, outputs: {count: /c},"
        " params: {every: 4}}\n"
    )
    res = run(graph(tmp_path, text, rec), rec, tmp_path / "o.mcap")
    assert isinstance(res.error, StageFailed)
    t3 = int(round(3 * S / 30))
    msg = str(res.error)
    assert "'boom'" in msg and "/x" in msg and f"{t3} ns" in msg and "injected fault on message 4" in msg
    # the recording is valid and holds what came before the failure
    counts = [p.value for topic, _t, p in read(tmp_path / "o.mcap") if topic == "/c"]
    assert counts == [1.0, 2.0, 3.0]


def test_on_error_skip_and_restart(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=10)
    base = (
        "stages:\n  - {name: f, uses: util.fault, inputs: {in: /x}, outputs: {count: /c},"
        " params: {every: 4}, "
    )
    res = run(graph(tmp_path, base + "on_error: skip}\n", rec), rec, tmp_path / "s.mcap")
    assert [p.value for tp, _t, p in read(tmp_path / "s.mcap") if tp == "/c"] == [1, 2, 3, 5, 6, 7, 9, 10]
    assert res.stats[0]["errors"] == 2 and res.error is None
    res = run(graph(tmp_path, base + "on_error: restart}\n", rec), rec, tmp_path / "r.mcap")
    # a restarted instance starts counting again
    assert [p.value for tp, _t, p in read(tmp_path / "r.mcap") if tp == "/c"] == [1, 2, 3, 1, 2, 3, 1, 2]
    assert res.stats[0]["errors"] == 2 and res.stats[0]["restarts"] == 2


def test_wrong_output_type_is_a_stage_error(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=3)
    text = "stages:\n  - {name: bad, uses: t.badout, inputs: {x: /x}, outputs: {y: /y}}\n"
    res = run(graph(tmp_path, text, rec), rec)
    assert res.error is not None and "emitted Image on port 'y', declared Scalar" in str(res.error)


def test_setup_config_error(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=3)
    text = "stages:\n  - {name: f, uses: util.fault, inputs: {in: /x}, params: {fail_setup: true}}\n"
    with pytest.raises(SetupFailed, match="stage 'f' \\(util.fault\\): stage 'f' was asked to fail"):
        run(graph(tmp_path, text, rec), rec)


def test_stop_request_ends_replay_cleanly(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=10)
    g = graph(tmp_path, CHAIN, rec)
    sched = Scheduler(g, input_path=rec)
    sched.stop()
    res = sched.run()
    assert res.stopped == "interrupted" and res.messages == len(g.nodes)  # only the stats were written


def test_opaque_stages_skip_decoding(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from mlrecon.runtime import messages

    rec = make_recording(tmp_path / "in.mcap", n=6)
    calls: list[str] = []
    real = messages.decode

    def counting(schema: str, data: bytes) -> Any:
        calls.append(schema)
        return real(schema, data)

    monkeypatch.setattr(messages, "decode", counting)
    chain = "stages:\n  - {name: p, uses: util.passthrough, inputs: {in: /x}, outputs: {out: /y}}\n"
    run(graph(tmp_path, chain, rec), rec, tmp_path / "o.mcap")
    assert calls == []  # nobody looks inside: bytes go straight through
    monkeypatch.setattr(messages, "decode", real)
    assert digests(tmp_path / "o.mcap")["/y"] == digests(rec)["/x"]
    monkeypatch.setattr(messages, "decode", counting)
    Log.seen = []
    text = chain + "  - {name: log, uses: t.log, inputs: {a: /y}, outputs: {out: /z}}\n"
    run(graph(tmp_path, text, rec), rec)
    assert len(calls) == 6 and [v for *_, v in Log.seen] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


def test_foreign_channels_pass_through_or_are_left_out_with_a_warning(tmp_path: Path) -> None:
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from mcap.writer import Writer

    from mlrecon.io.mcap_io import file_descriptor_set

    rec = tmp_path / "foreign.mcap"
    with open(rec, "wb") as f:
        w = Writer(f)
        w.start()
        log_schema = w.register_schema("foxglove.Log", "protobuf", file_descriptor_set(Log))
        log_ch = w.register_channel("/log", "protobuf", log_schema)
        json_ch = w.register_channel("/json", "json", 0)
        x_schema = w.register_schema("mlrecon.Scalar", "protobuf", file_descriptor_set(type(_scalar_pb())))
        x_ch = w.register_channel("/x", "protobuf", x_schema)
        for i in range(3):
            w.add_message(log_ch, i, Log(message=f"hello {i}").SerializeToString(), i)
            w.add_message(json_ch, i, b'{"a": 1}', i)
            w.add_message(x_ch, i, _scalar_pb(float(i)).SerializeToString(), i)
        w.finish()
    g = graph(
        tmp_path,
        "stages:\n  - {name: p, uses: util.passthrough, inputs: {in: /x}, outputs: {out: /y}}\n",
        rec,
    )
    res = run(g, rec, tmp_path / "o.mcap")
    assert res.error is None
    got = digests(tmp_path / "o.mcap")
    assert set(got) == {"/log", "/x", "/y"} and got["/log"] == digests(rec)["/log"]
    assert any("/json" in w and "not copied" in w for w in res.warnings)
    schemas = {topic: s for topic, s, _t, _d in read_raw(tmp_path / "o.mcap")}
    assert schemas["/log"] == "foxglove.Log"


def _scalar_pb(value: float = 0.0) -> Any:
    from mlrecon.runtime.messages import PbScalar

    return PbScalar(value=value)
