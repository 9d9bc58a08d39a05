"""Generic utility stages: pass-through, a slow stage for load tests, a fault injector, a synthetic source
and an MCAP file sink restricted to allowed folders."""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.runtime.messages import Image, Scalar
from mlrecon.runtime.stage import (
    ANY,
    Encoded,
    InputPort,
    Out,
    OutputPort,
    Param,
    Stage,
    StageConfigError,
    register_stage,
)


@register_stage("util.passthrough")
class Passthrough(Stage):
    """Emit every message it receives unchanged, at the same log time (for wiring, renaming and benches)."""

    opaque = True
    inputs = {"in": InputPort(ANY, "any message")}
    outputs = {"out": OutputPort(ANY, "the same message (same type as the input)")}

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        return (Out("out", log_time_ns, payload),)


@register_stage("util.slow")
class Slow(Stage):
    """Pass messages through after sleeping ``delay_s`` of wall time each: a deliberately slow stage for
    load and drop-policy tests. It is the one stage that touches the clock on purpose."""

    opaque = True
    inputs = {"in": InputPort(ANY, "any message", policy="drop-oldest", queue=4)}
    outputs = {"out": OutputPort(ANY, "the same message")}
    params = {"delay_s": Param(float, 0.1, "wall-clock time spent per message, seconds", min=0.0, max=60.0)}

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        time.sleep(self.config["delay_s"])
        return (Out("out", log_time_ns, payload),)


@register_stage("util.fault")
class Fault(Stage):
    """Fail on purpose: raise on every ``every``-th message since the stage was (re)created, otherwise emit
    the count of messages this instance has seen as a Scalar. For testing ``on_error`` policies."""

    inputs = {"in": InputPort(ANY, "any message")}
    outputs = {"count": OutputPort(Scalar, "messages seen by this instance, including the one just received")}
    params = {
        "every": Param(int, 3, "raise on every n-th message", min=1),
        "fail_setup": Param(bool, False, "raise StageConfigError in setup instead"),
    }

    def setup(self) -> None:
        if self.config["fail_setup"]:
            raise StageConfigError(f"stage {self.name!r} was asked to fail its setup (fail_setup: true)")
        self.seen = 0

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        self.seen += 1
        if self.seen % self.config["every"] == 0:
            raise RuntimeError(f"injected fault on message {self.seen}")
        return (Out("count", log_time_ns, Scalar(float(self.seen), "count")),)


@register_stage("source.synthetic")
class Synthetic(Stage):
    """Generate synthetic frames at ``rate_hz`` from ``context.rng``: an RGB image, a depth image (metres,
    with some zero = no-data pixels) and a Scalar, all at the same log time. Log time starts at
    ``start_s``; in replay ``duration_s`` must be positive, in live mode 0 means run until stopped."""

    outputs = {
        "color": OutputPort(Image, "rgb8 (H, W, 3) noise image"),
        "depth": OutputPort(Image, "32FC1 (H, W) depth in metres, 0 = no data"),
        "value": OutputPort(Scalar, "a uniform random number in [0, 1)"),
    }
    params = {
        "rate_hz": Param(float, 30.0, "frame rate in message time, Hz", min=1e-3, max=1e5),
        "duration_s": Param(
            float, 1.0, "seconds of message time to generate; 0 = unbounded (live only)", min=0.0
        ),
        "width": Param(int, 64, "image width, pixels", min=1, max=8192),
        "height": Param(int, 48, "image height, pixels", min=1, max=8192),
        "start_s": Param(float, 0.0, "log time of the first frame, seconds", min=0.0),
        "images": Param(bool, True, "emit color and depth (false: only the Scalar)"),
    }

    def setup(self) -> None:
        if self.config["duration_s"] == 0 and not self.context.live:
            raise StageConfigError(f"stage {self.name!r}: duration_s 0 (unbounded) works only with --live")

    def generate(self) -> Iterator[Out]:
        p = self.config
        rng = self.context.rng
        period = 1e9 / p["rate_hz"]
        n = int(round(p["duration_s"] * p["rate_hz"])) if p["duration_s"] > 0 else None
        t0 = int(round(p["start_s"] * 1e9))
        h, w = p["height"], p["width"]
        i = 0
        while n is None or i < n:
            t = t0 + int(round(i * period))
            if p["images"] and self.context.outputs.keys() & {"color", "depth"}:
                color = rng.integers(0, 256, size=(h, w, 3)).astype(np.uint8)
                depth = rng.uniform(0.3, 1.5, size=(h, w)).astype(np.float32)
                depth[rng.random((h, w)) < 0.05] = 0.0
                yield Out("color", t, Image(color, "rgb8", "camera"))
                yield Out("depth", t, Image(depth, "32FC1", "camera"))
            yield Out("value", t, Scalar(float(rng.random()), "synthetic"))
            i += 1


@register_stage("sink.mcap")
class McapSink(Stage):
    """Write every message it receives to its own MCAP file at ``path``, each on the channel it came from.
    Wire any number of inputs (``inputs: {a: /camera/color, b: /us/image}``). The path must lie under an
    allowed folder (by default ``out/`` and ``recordings/`` beside the graph file or the working
    directory)."""

    opaque = True
    variadic_inputs = InputPort(ANY, "any message; recorded on its input channel's name")
    params = {
        "path": Param(str, doc="output .mcap file (relative to the graph file's folder)", path=True),
        "compression": Param(str, "zstd", "chunk compression", choices=("zstd", "lz4", "none")),
    }

    def setup(self) -> None:
        from mlrecon.io.mcap_io import Recorder

        target = self.context.writable_path(self.config["path"])
        if target.suffix != ".mcap":
            raise StageConfigError(f"stage {self.name!r}: path {target} must end in .mcap")
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        self.path = target
        self._rec = Recorder(target, compression=self.config["compression"])

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        topic = self.context.inputs.get(port, f"/{port}")
        if isinstance(payload, Encoded):  # recorded bytes nobody decoded: store them as they are
            self._rec.write_encoded(topic, log_time_ns, payload.schema, payload.data)
        else:
            self._rec.write(topic, log_time_ns, payload)
        return ()

    def finish(self) -> Iterable[Out]:
        self._rec.close()
        return ()

    def written_files(self) -> list[Path]:
        path = getattr(self, "path", None)
        return [path] if path is not None else []

    def close(self) -> None:
        rec = getattr(self, "_rec", None)
        if rec is not None:
            rec.close()
