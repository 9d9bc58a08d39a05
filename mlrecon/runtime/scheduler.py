"""The scheduler: deterministic replay, and live / realtime mode with bounded per-port queues.

Replay (the default) merges the input recording's messages with the source stages' ``generate()`` output in
log-time order (ties broken by a sequence number), delivers each message to each subscribed stage port in
graph-file order, calls ``process`` synchronously and feeds the outputs back into the time-ordered queue, so
two runs over one recording write identical channels on any machine. At end of stream ``finish()`` is called
in topological order and what it returns is delivered before the next stage finishes.

Live (``--live``: device / wall time) and realtime (``--realtime``: the recording paced at recorded speed)
run every stage as an asyncio task fed by bounded queues, one per input port, with the port's policy
(``block``, ``drop-oldest``, ``latest``); ``process`` runs in a worker thread (``asyncio.to_thread``) so that
numpy / onnxruntime / OpenCL work releases the event loop. Sources and the recording reader run in threads.

Both modes keep per-stage statistics (messages in and out, drops, cadence skips, errors, processing latency
p50/p99) and write them as :class:`~mlrecon.runtime.messages.StageStats` on ``/runtime/stats``.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import functools
import heapq
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mlrecon.runtime import messages
from mlrecon.runtime.graph import STATS_CHANNEL
from mlrecon.runtime.messages import StageStats
from mlrecon.runtime.stage import ANY, Encoded, InputPort, Out, Stage, StageConfigError, StageContext
from mlrecon.runtime.validate import Graph, Node

_RING = 1 << 14
MAX_WARNINGS = 100


class Sink(Protocol):
    """Anything that takes every published message (the Rerun sink)."""

    def log(self, topic: str, log_time_ns: int, payload: Any) -> None: ...


class Writer(Protocol):
    """The recording interface the scheduler needs (:class:`mlrecon.io.mcap_io.Recorder`)."""

    def write(self, topic: str, log_time_ns: int, payload: Any) -> None: ...

    def write_encoded(self, topic: str, log_time_ns: int, schema_name: str, data: bytes) -> None: ...


class StageFailed(Exception):
    """A stage with ``on_error: stop`` raised; the message names the stage, the channel and the log time."""

    def __init__(self, stage: str, channel: str, log_time_ns: int, error: BaseException) -> None:
        self.stage, self.channel, self.log_time_ns, self.error = stage, channel, log_time_ns, error
        super().__init__(f"{failure_text(stage, channel, log_time_ns)}: {type(error).__name__}: {error}")


def failure_text(stage: str, channel: str, log_time_ns: int) -> str:
    """``stage 'x' failed on /chan at log time T ns (S s)``; for ``finish`` / ``generate`` (no message,
    ``log_time_ns < 0``): ``stage 'x' failed at the end of the stream (finish)``."""
    if log_time_ns < 0:
        where = "at the end of the stream" if channel == "(finish)" else "while generating"
        return f"stage {stage!r} failed {where} {channel}"
    return f"stage {stage!r} failed on {channel} at log time {log_time_ns} ns ({log_time_ns / 1e9:.6f} s)"


class SetupFailed(Exception):
    """A stage's ``setup`` raised :class:`StageConfigError`: one sentence naming the stage."""


def stage_seed(graph_seed: int, stage_name: str) -> list[int]:
    """Seed sequence of a stage's generator: the graph seed and a stable hash (crc32) of the stage name."""
    return [int(graph_seed), zlib.crc32(stage_name.encode("utf-8"))]


# ---------------------------------------------------------------------------------------------------------
# Per-stage state: statistics, cadence, error policy
# ---------------------------------------------------------------------------------------------------------


class Stats:
    """Counters and a ring of recent processing latencies (wall seconds) of one stage."""

    __slots__ = (
        "stage",
        "messages_in",
        "messages_out",
        "drops",
        "skipped",
        "errors",
        "restarts",
        "_lat",
        "_n",
    )

    def __init__(self, stage: str) -> None:
        self.stage = stage
        self.messages_in = self.messages_out = self.drops = self.skipped = self.errors = self.restarts = 0
        self._lat = [0.0] * _RING
        self._n = 0

    def latency(self, seconds: float) -> None:
        self._lat[self._n & (_RING - 1)] = seconds
        self._n += 1

    def percentiles(self) -> tuple[float, float]:
        """p50 and p99 of the last ``16384`` processing latencies, seconds (0 if none)."""
        n = min(self._n, _RING)
        if n == 0:
            return 0.0, 0.0
        a = np.asarray(self._lat[:n])
        p50, p99 = np.percentile(a, [50, 99])
        return float(p50), float(p99)

    def message(self) -> StageStats:
        p50, p99 = self.percentiles()
        return StageStats(self.stage, self.messages_in, self.messages_out, self.drops, p50, p99, self.errors)

    def to_json(self) -> dict[str, Any]:
        p50, p99 = self.percentiles()
        return {
            "stage": self.stage,
            "messages_in": self.messages_in,
            "messages_out": self.messages_out,
            "drops": self.drops,
            "cadence_skipped": self.skipped,
            "errors": self.errors,
            "restarts": self.restarts,
            "latency_p50_s": p50,
            "latency_p99_s": p99,
        }


class Cadence:
    """Consume at most one message per period of *message* time: the first message at or after each tick
    ``t0 + k * period`` (t0 = the first message's log time)."""

    __slots__ = ("period", "t0", "next")

    def __init__(self, hz: float) -> None:
        self.period = max(1, int(round(1e9 / hz)))
        self.t0: int | None = None
        self.next = 0

    def take(self, t: int) -> bool:
        if self.t0 is None:
            self.t0 = t
        elif t < self.next:
            return False
        self.next = self.t0 + ((t - self.t0) // self.period + 1) * self.period
        return True


class Runner:
    """One stage instance with its wiring, statistics, cadence state and error policy."""

    def __init__(
        self,
        node: Node,
        make_context: Callable[[Node], StageContext],
        warn: Callable[[str], None] | None = None,
    ) -> None:
        self.node = node
        self._warn = warn
        self.name = node.name
        self.stats = Stats(node.name)
        self._make_context = make_context
        self.cadence = {p: Cadence(ip.cadence_hz) for p, ip in node.ports.items() if ip.cadence_hz}
        self.out_channel = dict(node.outputs)
        self.out_type = {p: node.cls.outputs[p].type for p in node.outputs}
        self.on_error = node.on_error
        self.stage = self._create()

    def _create(self) -> Stage:
        stage = self.node.cls(dict(self.node.params), self._make_context(self.node))
        try:
            stage.setup()
        except StageConfigError as e:
            raise SetupFailed(f"stage {self.name!r} ({self.node.uses}): {e}") from None
        return stage

    def restart(self) -> None:
        self.stats.restarts += 1
        try:
            self.stage.close()
        except Exception:  # noqa: BLE001 - a failing instance may fail to close too
            pass
        self.stage = self._create()

    def accept(self, port: str, t: int) -> bool:
        """Cadence gate (counts what it skips)."""
        c = self.cadence.get(port)
        if c is None or c.take(t):
            return True
        self.stats.skipped += 1
        return False

    def check_outputs(self, outs: list[Out]) -> None:
        for o in outs:
            t = self.out_type.get(o.port)
            if t is None and o.port not in self.node.cls.outputs:
                raise TypeError(f"emitted on port {o.port!r}, which the stage does not declare")
            if t is not None and t is not ANY and type(o.payload) is not t:
                raise TypeError(
                    f"emitted {type(o.payload).__name__} on port {o.port!r}, declared {t.__name__}"
                )

    def handle(self, exc: BaseException, channel: str, t: int) -> None:
        """Apply the stage's ``on_error`` policy to an exception raised while processing."""
        self.stats.errors += 1
        if self.on_error == "stop":
            raise StageFailed(self.name, channel, t, exc) from exc
        if self._warn is not None:
            then = "message skipped" if self.on_error == "skip" else "stage restarted"
            self._warn(
                f"{failure_text(self.name, channel, t)}: {type(exc).__name__}: {exc}; "
                f"{then} (on_error: {self.on_error}, error {self.stats.errors})"
            )
        if self.on_error == "restart":
            self.restart()

    def process(self, port: str, channel: str, t: int, payload: Any) -> list[Out]:
        """Deliver one message (cadence already applied); returns the outputs, [] after a handled error."""
        st = self.stats
        st.messages_in += 1
        t0 = time.perf_counter()
        try:
            outs = self.stage.process(port, t, payload)
            outs = outs if isinstance(outs, list) else [] if outs is None else list(outs)
            self.check_outputs(outs)
        except Exception as e:  # noqa: BLE001 - the stage's failure policy decides
            st.latency(time.perf_counter() - t0)
            self.handle(e, channel, t)
            return []
        st.latency(time.perf_counter() - t0)
        st.messages_out += len(outs)
        return outs

    def finish(self) -> list[Out]:
        try:
            outs = list(self.stage.finish() or ())
            self.check_outputs(outs)
        except Exception as e:  # noqa: BLE001
            self.handle(e, "(finish)", -1)
            return []
        self.stats.messages_out += len(outs)
        return outs

    def generate(self) -> Iterator[Out]:
        """The source's messages; errors follow ``on_error`` (skip ends the source, restart starts anew)."""
        while True:
            it = iter(self.stage.generate())
            try:
                for o in it:
                    self.check_outputs([o])
                    self.stats.messages_out += 1
                    yield o
                return
            except StageFailed:
                raise
            except Exception as e:  # noqa: BLE001
                self.stats.errors += 1
                if self.on_error == "stop":
                    raise StageFailed(self.name, "(generate)", -1, e) from e
                if self._warn is not None:
                    then = "source ended" if self.on_error == "skip" else "source restarted"
                    self._warn(
                        f"{failure_text(self.name, '(generate)', -1)}: {type(e).__name__}: {e}; "
                        f"{then} (on_error: {self.on_error})"
                    )
                if self.on_error == "skip":
                    return
                self.restart()

    def close(self) -> None:
        try:
            self.stage.close()
        except Exception:  # noqa: BLE001 - closing must not hide the run's own outcome
            pass


# ---------------------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class RunResult:
    """What a run did.

    ``stopped`` is ``None`` after a complete run, ``"interrupted"`` after :meth:`Scheduler.stop`;
    ``error`` holds the :class:`StageFailed` that stopped it, if any.
    """

    stats: list[dict[str, Any]]
    messages: int
    first_ns: int | None
    last_ns: int | None
    wall_s: float
    stopped: str | None = None
    error: StageFailed | None = None
    warnings: list[str] = dataclasses.field(default_factory=list)
    warning_count: int = 0
    files: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    """Files written by sink stages, by stage name."""


class Scheduler:
    """Run a validated :class:`Graph`.

    Parameters
    ----------
    graph : Graph
    input_path : Path, optional
        Recording to replay (its channels in ``graph.from_recording`` are read).
    recorder : Writer, optional
        Where recorded channels go (``graph.record``: None = every channel).
    sink : Sink, optional
        Gets every published message (Rerun).
    mode : {"replay", "realtime", "live"}
    write_roots : tuple of Path
        Folders ``sink.*`` stages may write under.
    cache_dir : Path
    duration_s : float, optional
        Live / realtime: stop after this much wall time.
    stats_interval_s : float
        Live / realtime: how often ``/runtime/stats`` is written, wall seconds.
    stall_s : float
        Live / realtime: warn when a source (or the recording) has delivered nothing for this long, and
        again when it resumes.
    log : callable
        Warnings.
    """

    def __init__(
        self,
        graph: Graph,
        *,
        input_path: Path | None = None,
        recorder: Writer | None = None,
        sink: Sink | None = None,
        mode: str = "replay",
        write_roots: tuple[Path, ...] = (),
        cache_dir: Path = Path(".mlrecon-cache"),
        duration_s: float | None = None,
        stats_interval_s: float = 1.0,
        stall_s: float = 2.0,
        log: Callable[[str], None] | None = None,
        progress: Callable[[int, int | None], None] | None = None,
    ) -> None:
        if mode not in ("replay", "realtime", "live"):
            raise ValueError(f"mode {mode!r}")
        self.graph = graph
        self.input_path = input_path
        self.recorder = recorder
        self.sink = sink
        self.mode = mode
        self.write_roots = write_roots
        self.cache_dir = cache_dir
        self.duration_s = duration_s
        self.stats_interval_s = stats_interval_s
        self.stall_s = stall_s
        self.warnings: list[str] = []
        self.warning_count = 0
        self._log = log
        self._progress = progress
        self._end = threading.Event()
        self._interrupted = False
        self._record = None if graph.record is None else set(graph.record)
        self.runners: list[Runner] = []
        self._subs = graph.subscribers()
        # channels some non-opaque stage reads: only their recorded bytes need decoding
        self._decode_for = {
            ch: any(not graph.nodes[i].cls.opaque for i, _ in targets) for ch, targets in self._subs.items()
        }
        self._last_t: int | None = None
        self._first_t: int | None = None
        self._topics: list[str] = []
        self._count = 0

    # -- shared pieces ----------------------------------------------------------------------------------
    def stop(self) -> None:
        """Ask the run to stop soon (signal handlers call this); the recording is closed properly."""
        self._interrupted = True
        self._end.set()

    def warn(self, message: str) -> None:
        """Report a warning; the first ``MAX_WARNINGS`` are kept and logged, the rest only counted."""
        self.warning_count += 1
        if len(self.warnings) < MAX_WARNINGS:
            self.warnings.append(message)
            if self._log is not None:
                self._log(message)
        elif self.warning_count == MAX_WARNINGS + 1 and self._log is not None:
            self._log(f"more than {MAX_WARNINGS} warnings; counting the rest")

    def _context(self, node: Node) -> StageContext:
        rng = np.random.default_rng(stage_seed(self.graph.seed, node.name))
        return StageContext(
            name=node.name,
            rng=rng,
            settings=self.graph.settings,
            base_dir=self.graph.base_dir,
            cache_dir=self.cache_dir,
            live=self.mode != "replay",
            log=functools.partial(self._stage_warn, node.name),
            inputs=dict(node.inputs),
            outputs=dict(node.outputs),
            write_roots=self.write_roots,
        )

    def _stage_warn(self, stage: str, message: str) -> None:
        """A stage's ``context.log``: the message prefixed with the stage name (once, if it has it)."""
        self.warn(message if message.startswith(f"{stage}: ") else f"{stage}: {message}")

    def _create_runners(self) -> None:
        self.runners = []
        for node in self.graph.nodes:
            self.runners.append(Runner(node, self._context, self.warn))

    def _emit(self, channel: str, t: int, payload: Any, raw: tuple[str, bytes] | None) -> None:
        """Record and log one published message (not the delivery)."""
        self._count += 1
        if self._first_t is None:
            self._first_t = t
        if self._last_t is None or t > self._last_t:
            self._last_t = t
        rec = self.recorder
        if rec is not None and (self._record is None or channel in self._record):
            if raw is not None:
                rec.write_encoded(channel, t, raw[0], raw[1])
            else:
                rec.write(channel, t, payload)
        if self.sink is not None:
            if (payload is None or type(payload) is Encoded) and raw is not None:
                if raw[0] not in messages.BY_SCHEMA:
                    return  # a foreign channel copied through: the viewer gets what mlrecon can decode
                try:
                    payload = messages.decode(raw[0], raw[1])
                except messages.DecodeError:
                    return
            self.sink.log(channel, t, payload)

    def _prepare(
        self, channel: str, t: int, payload: Any, raw: tuple[str, bytes] | None, deliver: bool
    ) -> tuple[Any, tuple[str, bytes] | None, bool]:
        """Decode a recorded (or still encoded) message if a non-opaque stage will read it.

        Returns (payload, raw, ok); ok is False when the bytes do not decode (warned, message skipped).
        """
        if type(payload) is Encoded and raw is None:
            raw = (payload.schema, payload.data)
        if raw is None or not deliver or (payload is not None and type(payload) is not Encoded):
            return payload, raw, True
        if self._decode_for.get(channel, False):
            try:
                return messages.decode(raw[0], raw[1]), raw, True
            except messages.DecodeError as e:
                self.warn(f"skipped a message on {channel} at log time {t} ns: {e}")
                return None, raw, False
        return (Encoded(raw[0], raw[1]) if payload is None else payload), raw, True

    def _write_stats(self) -> None:
        t = self._last_t if self._last_t is not None else 0
        for r in self.runners:
            self._emit(STATS_CHANNEL, t, r.stats.message(), None)

    def _result(self, wall: float, stopped: str | None, error: StageFailed | None) -> RunResult:
        return RunResult(
            [r.stats.to_json() for r in self.runners],
            self._count,
            self._first_t,
            self._last_t,
            wall,
            stopped,
            error,
            list(self.warnings),
            self.warning_count,
            self._files(),
        )

    def _files(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for r in self.runners:
            try:
                files = [str(f) for f in r.stage.written_files()]
            except Exception:  # noqa: BLE001 - a summary must not fail the run
                files = []
            if files:
                out[r.name] = files
        return out

    def _recorded_topics(self) -> list[str]:
        """The recording's channels to read: those stages read, plus pass-through channels the output can
        carry. A channel of a schema mlrecon does not know is copied with the recording's own schema bytes
        when they are protobuf; anything else is left out with a warning."""
        if self.input_path is None or not self.graph.from_recording:
            return []
        from mlrecon.runtime.channels import recorded_channels

        info = recorded_channels(self.input_path)
        keep: list[str] = []
        for topic in sorted(self.graph.from_recording):
            ch = info.get(topic)
            if ch is None:
                continue
            if topic in self._subs or ch.schema_name in messages.BY_SCHEMA:
                keep.append(topic)
                continue
            if self.recorder is None:
                continue  # nobody reads it and nothing records it
            register = getattr(self.recorder, "channel_id", None)
            if ch.message_encoding == "protobuf" and ch.schema_encoding == "protobuf" and ch.schema_data:
                if register is not None:
                    register(topic, ch.schema_name, ch.schema_data)
                keep.append(topic)
            else:
                self.warn(
                    f"recorded channel {topic} ({ch.message_encoding or 'no'} messages, schema "
                    f"{ch.schema_name or 'none'!r}) is not copied to the output: only protobuf channels with "
                    "their schema can be"
                )
        return keep

    def _recording(self) -> Iterator[tuple[str, str, int, bytes]]:
        if self.input_path is None or not self._topics:
            return iter(())
        from mlrecon.io.mcap_io import read_raw

        return read_raw(self.input_path, topics=self._topics)

    def run(self) -> RunResult:
        """Run to the end of the input (or until stopped); always closes every stage."""
        t0 = time.perf_counter()
        error: StageFailed | None = None
        try:
            self._topics = self._recorded_topics()
            self._create_runners()
            if self.mode == "replay":
                self._replay()
            else:
                asyncio.run(self._live())
        except StageFailed as e:
            error = e
        finally:
            for r in self.runners:
                r.close()
        self._write_stats()
        stopped = "interrupted" if self._interrupted else None
        return self._result(time.perf_counter() - t0, stopped, error)

    # -- replay -------------------------------------------------------------------------------------------
    def _replay(self) -> None:
        heap: list[tuple[int, int, int, str, Any, tuple[str, bytes] | None]] = []
        push = heapq.heappush
        pop = heapq.heappop
        seq = 0
        subs = self._subs
        runners = self.runners
        prepare = self._prepare
        # producers: -1 = the recording, i >= 0 = source stage i; each keeps one pending message in the heap
        producers: dict[int, Iterator[Any]] = {}
        rec_it = self._recording()
        producers[-1] = rec_it
        for r in runners:
            if r.node.cls.is_source():
                producers[r.node.index] = r.generate()

        def refill(pid: int) -> None:
            nonlocal seq
            it = producers.get(pid)
            if it is None:
                return
            while True:
                try:
                    item = next(it)
                except StopIteration:
                    del producers[pid]
                    return
                if pid < 0:
                    topic, schema, t, data = item
                    push(heap, (t, seq, -1, topic, None, (schema, data)))
                    seq += 1
                    return
                ch = runners[pid].out_channel.get(item.port)
                if ch is not None:
                    push(heap, (item.log_time_ns, seq, pid, ch, item.payload, None))
                    seq += 1
                    return

        for pid in list(producers):
            refill(pid)
        stop = self._end
        progress = self._progress
        next_report = time.monotonic() + 2.0
        finishing = iter(self.graph.order)
        while True:
            if stop.is_set():
                return
            if not heap:
                # end of stream: finish the next stage in topological order, deliver what it owes
                idx = next(finishing, None)
                if idx is None:
                    return
                r = runners[idx]
                for o in r.finish():
                    ch = r.out_channel.get(o.port)
                    if ch is not None:
                        push(heap, (o.log_time_ns, seq, -2, ch, o.payload, None))
                        seq += 1
                continue
            t, _, pid, channel, payload, raw = pop(heap)
            if progress is not None and not self._count & 1023:
                now = time.monotonic()
                if now >= next_report:
                    next_report = now + 2.0
                    progress(self._count, self._last_t)
            if pid != -2:
                refill(pid)
            targets = subs.get(channel)
            if raw is not None or type(payload) is Encoded:
                payload, raw, ok = prepare(channel, t, payload, raw, bool(targets))
                if not ok:
                    continue
            self._emit(channel, t, payload, raw)
            if not targets:
                continue
            for idx, port in targets:
                r = runners[idx]
                if r.cadence and not r.accept(port, t):
                    continue
                for o in r.process(port, channel, t, payload):
                    ch = r.out_channel.get(o.port)
                    if ch is None:
                        continue
                    # a message passed on unchanged keeps its recorded bytes (no re-encoding)
                    keep = raw if (o.payload is payload and o.log_time_ns == t) else None
                    push(heap, (o.log_time_ns, seq, -2, ch, o.payload, keep))
                    seq += 1

    # -- live / realtime ----------------------------------------------------------------------------------
    async def _live(self) -> None:
        loop = asyncio.get_running_loop()
        engine = _LiveEngine(self, loop)
        await engine.run()


class PortQueue:
    """A bounded queue of one input port with its live-mode policy.

    ``block`` makes the publisher wait for room; ``drop-oldest`` discards the oldest queued message;
    ``latest`` keeps only the newest message. Discarded messages are counted in the stage's ``drops``.
    """

    def __init__(self, spec: InputPort, stats: Stats, ready: asyncio.Event) -> None:
        self.policy = spec.policy
        self.capacity = 1 if spec.policy == "latest" else max(1, spec.queue)
        self.items: collections.deque[tuple[int, int, str, Any]] = collections.deque()
        self.stats = stats
        self.ready = ready
        self.space = asyncio.Event()
        self.space.set()

    def __len__(self) -> int:
        return len(self.items)

    async def put(self, item: tuple[int, int, str, Any]) -> int:
        """Enqueue; returns how many messages were discarded to make room."""
        dropped = 0
        if len(self.items) >= self.capacity:
            if self.policy == "block":
                while len(self.items) >= self.capacity:
                    self.space.clear()
                    await self.space.wait()
            else:
                while len(self.items) >= self.capacity:
                    self.items.popleft()
                    dropped += 1
                self.stats.drops += dropped
        self.items.append(item)
        self.ready.set()
        return dropped

    def pop(self) -> tuple[int, int, str, Any]:
        item = self.items.popleft()
        self.space.set()
        return item


class _LiveEngine:
    """Live and realtime execution: one asyncio task per stage, producers in threads."""

    def __init__(self, sched: Scheduler, loop: asyncio.AbstractEventLoop) -> None:
        self.s = sched
        self.loop = loop
        self.seq = 0
        self.inflight = 0
        self.idle = asyncio.Event()
        self.idle.set()
        self.ready: dict[int, asyncio.Event] = {}
        self.queues: dict[int, dict[str, PortQueue]] = {}
        for r in sched.runners:
            ev = asyncio.Event()
            self.ready[r.node.index] = ev
            self.queues[r.node.index] = {p: PortQueue(ip, r.stats, ev) for p, ip in r.node.ports.items()}
        self.failure: Exception | None = None  # the first failure; raised after the clean-up
        self.wall0 = time.monotonic()
        self.last_seen: dict[str, float] = {}
        self.stalled: set[str] = set()

    def _done_one(self, n: int = 1) -> None:
        self.inflight -= n
        if self.inflight <= 0:
            self.inflight = 0
            self.idle.set()

    async def publish(self, channel: str, t: int, payload: Any, raw: tuple[str, bytes] | None) -> None:
        s = self.s
        targets = s._subs.get(channel)
        if raw is not None or type(payload) is Encoded:
            payload, raw, ok = s._prepare(channel, t, payload, raw, bool(targets))
            if not ok:
                return
        s._emit(channel, t, payload, raw)
        if not targets:
            return
        for idx, port in targets:
            r = s.runners[idx]
            if r.cadence and not r.accept(port, t):
                continue
            self.seq += 1
            self.inflight += 1
            self.idle.clear()
            dropped = await self.queues[idx][port].put((t, self.seq, channel, payload))
            if dropped:
                self._done_one(dropped)

    async def stage_task(self, r: Runner) -> None:
        queues = self.queues[r.node.index]
        ready = self.ready[r.node.index]
        while True:
            await ready.wait()
            best: PortQueue | None = None
            best_port = ""
            for port, q in queues.items():
                if q.items and (best is None or q.items[0][:2] < best.items[0][:2]):
                    best, best_port = q, port
            if best is None:
                ready.clear()
                continue
            t, _, channel, payload = best.pop()
            try:
                outs = await asyncio.to_thread(r.process, best_port, channel, t, payload)
            except Exception as e:  # noqa: BLE001 - StageFailed, SetupFailed on restart, or a runtime bug
                self._fail(e)
                self._done_one()
                return
            for o in outs:
                ch = r.out_channel.get(o.port)
                if ch is not None:
                    await self.publish(ch, o.log_time_ns, o.payload, None)
            self._done_one()

    def _pace(self, t: int, t_first: int) -> bool:
        """Sleep until message time ``t`` is due on the wall clock; False if the run was stopped meanwhile."""
        due = self.wall0 + (t - t_first) / 1e9
        while True:
            if self.s._end.is_set():
                return False
            if self.s.duration_s is not None and time.monotonic() - self.wall0 >= self.s.duration_s:
                return False
            delay = due - time.monotonic()
            if delay <= 0:
                return True
            time.sleep(min(delay, 0.05))

    def _submit(self, channel: str, t: int, payload: Any, raw: tuple[str, bytes] | None) -> None:
        fut = asyncio.run_coroutine_threadsafe(self.publish(channel, t, payload, raw), self.loop)
        while True:  # the block policy's back-pressure reaches the producer thread here
            try:
                fut.result(timeout=0.1)
                return
            except TimeoutError:
                if self.s._end.is_set():
                    fut.cancel()
                    return

    def _seen(self, producer: str) -> None:
        """A producer delivered a message: note when, and report the end of a stall."""
        now = time.monotonic()
        if producer in self.stalled:
            self.stalled.discard(producer)
            self.s.warn(f"{producer} resumed after {now - self.last_seen[producer]:.1f} s without messages")
        self.last_seen[producer] = now

    def produce_recording(self) -> None:
        if self.s.input_path is None or not self.s._topics:
            return
        name = "the input recording"
        self._seen(name)
        t_first: int | None = None
        try:
            for topic, schema, t, data in self.s._recording():
                if t_first is None:
                    t_first = t
                if not self._pace(t, t_first):
                    return
                self._seen(name)
                self._submit(topic, t, None, (schema, data))
        finally:
            self.last_seen.pop(name, None)

    def produce_source(self, r: Runner) -> None:
        name = f"source {r.name!r}"
        self._seen(name)
        t_first: int | None = None
        try:
            for o in r.generate():
                if t_first is None:
                    t_first = o.log_time_ns
                if not self._pace(o.log_time_ns, t_first):
                    return
                self._seen(name)
                ch = r.out_channel.get(o.port)
                if ch is not None:
                    self._submit(ch, o.log_time_ns, o.payload, None)
        finally:
            self.last_seen.pop(name, None)

    async def _watchdog(self) -> None:
        """Warn once per stall when a producer has delivered nothing for ``stall_s``."""
        limit = self.s.stall_s
        while True:
            await asyncio.sleep(max(0.02, limit / 4))
            now = time.monotonic()
            for name, last in list(self.last_seen.items()):
                if now - last >= limit and name not in self.stalled:
                    self.stalled.add(name)
                    self.s.warn(f"{name} has delivered nothing for {limit:.1f} s (stream stopped?)")

    def _fail(self, error: Exception) -> None:
        """Remember the first failure and end the run (no task may wait forever on a dead one)."""
        if self.failure is None:
            self.failure = error
        self.s._end.set()

    async def _producer(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            await asyncio.to_thread(fn, *args)
        except Exception as e:  # noqa: BLE001
            self._fail(e)

    async def _stats_loop(self) -> None:
        while True:
            await asyncio.sleep(self.s.stats_interval_s)
            self.s._write_stats()

    async def run(self) -> None:
        s = self.s
        tasks = [asyncio.create_task(self.stage_task(r)) for r in s.runners if not r.node.cls.is_source()]
        stats = asyncio.create_task(self._stats_loop())
        watchdog = asyncio.create_task(self._watchdog())
        producers = [asyncio.create_task(self._producer(self.produce_recording))]
        producers += [
            asyncio.create_task(self._producer(self.produce_source, r))
            for r in s.runners
            if r.node.cls.is_source()
        ]
        end_wait = asyncio.create_task(asyncio.to_thread(s._end.wait))
        try:
            all_produced: asyncio.Future[Any] = asyncio.ensure_future(asyncio.gather(*producers))
            await asyncio.wait([all_produced, end_wait], return_when=asyncio.FIRST_COMPLETED)
            if not s._end.is_set():
                await self._drain(end_wait)
                for idx in s.graph.order:
                    if s._end.is_set():
                        break
                    r = s.runners[idx]
                    outs = await asyncio.to_thread(r.finish)
                    for o in outs:
                        ch = r.out_channel.get(o.port)
                        if ch is not None:
                            await self.publish(ch, o.log_time_ns, o.payload, None)
                    await self._drain(end_wait)
        except Exception as e:  # noqa: BLE001
            self._fail(e)
        finally:
            s._end.set()  # ends end_wait's thread and any producer still pacing
            for t in tasks + [stats, watchdog]:
                t.cancel()
            await asyncio.gather(*tasks, stats, watchdog, *producers, end_wait, return_exceptions=True)
        if self.failure is not None:
            raise self.failure

    async def _drain(self, end_wait: asyncio.Task[Any]) -> None:
        idle = asyncio.create_task(self.idle.wait())
        await asyncio.wait([idle, end_wait], return_when=asyncio.FIRST_COMPLETED)
        if not idle.done():
            idle.cancel()


def default_write_roots(graph_dir: Path, cwd: Path | None = None) -> tuple[Path, ...]:
    """Folders ``sink.*`` stages may write into: ``out/`` and ``recordings/`` beside the graph file and in
    the working directory."""
    cwd = Path.cwd() if cwd is None else cwd
    roots: list[Path] = []
    for base in (graph_dir, cwd):
        for sub in ("out", "recordings"):
            p = (base / sub).resolve()
            if p not in roots:
                roots.append(p)
    return tuple(roots)
