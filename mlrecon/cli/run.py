"""``mlrecon run [PIPELINE] [--input REC.mcap] [--output OUT.mcap] [--set ...] [--rerun | --rrd FILE]
[--realtime | --live] [--json]``: run a pipeline graph and say where its outputs are."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
import warnings
from pathlib import Path
from types import FrameType
from typing import Any

from mlrecon.errors import UserError
from mlrecon.runtime.graph import GraphError

DEFAULT_PIPELINE = Path("pipeline.yaml")
EXIT_SIGNAL: dict[int, int] = {int(signal.SIGINT): 130, int(signal.SIGTERM): 143}


def default_input(pipeline: Path, sets: list[str] | tuple[str, ...] = ()) -> Path | None:
    """The recording ``mlrecon run`` replays when no ``--input`` is given.

    None for a graph whose stages write every channel it reads (its source stages feed it: it runs on its
    own, as a ``ros2 launch`` of a camera driver does, whatever recordings lie about); otherwise
    ``recordings/default.mcap``, simulated on first use when the pipeline is the default one, and for
    another pipeline that file if it exists, else None (the graph's check then says which input has no
    writer)."""
    from mlrecon.cli.run_report import DEFAULT_RECORDING, ensure_default_recording
    from mlrecon.runtime.validate import check

    if pipeline.is_file() and check(pipeline, sets, {})[0] is not None:
        return None
    if DEFAULT_RECORDING.is_file():
        return DEFAULT_RECORDING
    if pipeline.resolve() == DEFAULT_PIPELINE.resolve():
        return ensure_default_recording()
    return None


def default_output(pipeline: Path, input_path: Path | None) -> Path:
    """``recordings/<input-stem>.out.mcap`` for a replay, ``out/<pipeline-stem>.mcap`` otherwise."""
    if input_path is not None:
        return Path("recordings") / f"{input_path.name.removesuffix('.mcap')}.out.mcap"
    return Path("out") / f"{pipeline.stem}.mcap"


def _input_metadata(input_path: Path | None) -> dict[str, dict[str, str]]:
    """Metadata records of the input recording ({} without one, or where its summary is unreadable)."""
    if input_path is None:
        return {}
    from mlrecon.io.mcap_io import read_metadata

    try:
        return read_metadata(input_path)
    except Exception:  # a damaged input is replayed with recovery; its metadata is only a courtesy
        return {}


def _settings_probe_mesh(graph: Any) -> Any:
    """The probe mesh the graph's ``probe.mesh`` setting names (the generated default without one), for the
    Rerun view; None where it cannot be read (the tracking stages report that themselves)."""
    import numpy as np

    from mlrecon.runtime.stage import StageContext
    from mlrecon.track.probe_model import probe_mesh_from_context

    rng = np.random.default_rng(0)  # unused: the context only resolves the probe settings
    context = StageContext("rerun", rng, settings=graph.settings, base_dir=graph.base_dir)
    try:
        return probe_mesh_from_context(context)
    except Exception:
        return None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "pipeline", nargs="?", type=Path, default=None, help="graph file (default ./pipeline.yaml)"
    )
    p.add_argument(
        "--input",
        "-i",
        type=Path,
        default=None,
        metavar="REC.mcap",
        help="recording to replay (default: the project's default recording, if any)",
    )
    p.add_argument(
        "--no-input", action="store_true", help="run on source stages only, even if a default exists"
    )
    p.add_argument(
        "--output",
        "-o",
        type=Path,
        default=None,
        metavar="OUT.mcap",
        help="where to record (default recordings/<input>.out.mcap or out/<pipeline>.mcap)",
    )
    p.add_argument("--no-output", action="store_true", help="record nothing")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="STAGE.PARAM=VALUE",
        help="override a param or a top-level setting (repeatable)",
    )
    viz = p.add_mutually_exclusive_group()
    viz.add_argument("--rerun", action="store_true", help="log every channel to a spawned Rerun viewer")
    viz.add_argument(
        "--rrd", type=Path, default=None, metavar="FILE", help="log every channel to a Rerun .rrd file"
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--realtime", action="store_true", help="replay at recorded speed with live semantics")
    mode.add_argument("--live", action="store_true", help="device / wall time, bounded queues per port")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="live / realtime: stop after S seconds of wall time",
    )
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd", help="recording chunks")
    p.add_argument(
        "--allow-write",
        action="append",
        type=Path,
        default=[],
        metavar="DIR",
        help="an extra folder sink stages may write into (repeatable)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


class _Signals:
    """Turn SIGINT / SIGTERM into a clean stop of the scheduler (the recording is finished properly)."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._target: Any = None
        self._old: dict[int, Any] = {}

    def install(self) -> None:
        for sig in EXIT_SIGNAL:
            self._old[sig] = signal.signal(sig, self._handle)

    def attach(self, scheduler: Any) -> None:
        self._target = scheduler
        if self.received is not None:
            scheduler.stop()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: give up waiting
        self.received = signum
        if self._target is not None:
            self._target.stop()

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _stats_table(stats: list[dict[str, Any]]) -> str:
    head = (
        f"{'stage':24s} {'in':>8s} {'out':>8s} {'drops':>7s} {'skip':>7s} {'errors':>6s} "
        f"{'p50 ms':>8s} {'p99 ms':>8s}"
    )
    rows = [head]
    for s in stats:
        rows.append(
            f"{s['stage'][:24]:24s} {s['messages_in']:8d} {s['messages_out']:8d} {s['drops']:7d} "
            f"{s['cadence_skipped']:7d} {s['errors']:6d} {s['latency_p50_s'] * 1e3:8.3f} "
            f"{s['latency_p99_s'] * 1e3:8.3f}"
        )
    return "\n".join(rows)


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: Any = None,
    line: str | None = None,
) -> None:
    """Library warnings (a damaged recording's skipped chunks...) as one ``mlrecon: warning:`` line, once
    (the recording is opened more than once: to validate the graph, then to replay it)."""
    text = str(message)
    if text not in _SHOWN:
        _SHOWN.add(text)
        print(f"mlrecon: warning: {text}", file=sys.stderr)


_SHOWN: set[str] = set()


def run(args: argparse.Namespace) -> int:
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from mlrecon.runtime.channels import recording_channels
    from mlrecon.runtime.scheduler import Scheduler, SetupFailed, default_write_roots
    from mlrecon.runtime.validate import load

    pipeline: Path = args.pipeline or DEFAULT_PIPELINE
    if not pipeline.is_file():
        what = (
            "is not a regular file, expected a pipeline file"
            if pipeline.exists()
            else "no such pipeline file"
        )
        raise UserError(f"{pipeline}: {what}" + ("" if args.pipeline else " (give PIPELINE)"))
    input_path: Path | None = None if args.no_input else (args.input or default_input(pipeline, args.sets))
    if args.input is not None and not args.input.is_file():
        what = (
            "is not a regular file, expected an MCAP recording"
            if args.input.exists()
            else "no such recording"
        )
        raise UserError(f"{args.input}: {what} (--input)")
    rec_channels = recording_channels(input_path) if input_path is not None else {}
    try:
        graph = load(pipeline, args.sets, rec_channels)
    except GraphError as e:
        for prob in e.problems:
            print(str(prob), file=sys.stderr)
        raise UserError(f"{pipeline}: {len(e.problems)} problem(s) in the graph; nothing was run") from None

    output: Path | None = None if args.no_output else (args.output or default_output(pipeline, input_path))
    if output is not None and input_path is not None and output.resolve() == input_path.resolve():
        raise UserError(f"--output {output} is the input recording; choose another file")
    if output is not None:
        # sink stages that write files (sink.volume) put them beside the output recording
        graph.settings.setdefault("run", {})["output"] = str(output.resolve())
    mode = "live" if args.live else "realtime" if args.realtime else "replay"
    roots = default_write_roots(graph.base_dir) + tuple(p.resolve() for p in args.allow_write)
    if output is not None:
        roots += (output.resolve().parent,)

    signals = _Signals()
    signals.install()
    recorder = sink = None
    try:
        if output is not None:
            from mlrecon.io.mcap_io import Recorder

            try:
                output.parent.mkdir(parents=True, exist_ok=True)
                recorder = Recorder(output, compression=args.compression)
            except OSError as e:
                raise UserError(f"--output {output}: cannot write it ({e.strerror or e})") from None
            recorder.add_metadata(
                "mlrecon.run",
                {
                    "pipeline": str(pipeline),
                    "input": str(input_path or ""),
                    "mode": mode,
                    "seed": str(graph.seed),
                    "sets": json.dumps(args.sets),
                },
            )
            # the input's own description (the simulator's "scene": seed, mode, probe mesh) travels with the
            # output, as a bag keeps its provenance, so that `mlrecon view OUT` and reports can use it
            for name, record in _input_metadata(input_path).items():
                if name != "mlrecon.run":
                    recorder.add_metadata(name, record)
        if args.rerun or args.rrd is not None:
            from mlrecon.runtime.rerun_sink import RerunSink

            sink = RerunSink(
                spawn=bool(args.rerun),
                rrd_path=str(args.rrd) if args.rrd else None,
                probe_mesh=_settings_probe_mesh(graph),
            )

        def warn(message: str) -> None:
            print(f"mlrecon: warning: {message}", file=sys.stderr)

        def progress(count: int, last_ns: int | None) -> None:
            at = f", log time {last_ns / 1e9:.1f} s" if last_ns is not None else ""
            print(f"mlrecon: {count} messages{at}", file=sys.stderr)

        sched = Scheduler(
            graph,
            input_path=input_path,
            recorder=recorder,
            sink=sink,
            mode=mode,
            write_roots=roots,
            duration_s=args.duration,
            log=warn,
            progress=None if args.json else progress,
        )
        signals.attach(sched)
        if not args.json:
            src = f"{input_path}" if input_path else "source stages"
            print(
                f"mlrecon: running {pipeline} ({len(graph.nodes)} stages, {mode}) on {src}", file=sys.stderr
            )
        t0 = time.perf_counter()
        try:
            result = sched.run()
        except SetupFailed as e:
            raise UserError(str(e)) from None
        wall = time.perf_counter() - t0
    finally:
        if recorder is not None:
            recorder.close()
        if sink is not None:
            sink.close()
        signals.restore()

    code = 0
    if result.error is not None:
        code = 1
    elif signals.received is not None:
        code = EXIT_SIGNAL[signals.received]
    summary: dict[str, Any] = {
        "pipeline": str(pipeline),
        "input": str(input_path) if input_path else None,
        "output": str(output) if output else None,
        "rrd": str(args.rrd) if args.rrd else None,
        "mode": mode,
        "messages": result.messages,
        "wall_s": wall,
        "stats": result.stats,
        "first_ns": result.first_ns,
        "last_ns": result.last_ns,
        "interrupted": result.stopped is not None,
        "error": str(result.error) if result.error else None,
        "warnings": result.warnings,
        "warning_count": result.warning_count,
        "files": result.files,
        "exit_code": code,
    }
    if args.json:
        if result.error is not None:
            print(f"mlrecon: {result.error}", file=sys.stderr)
        print(json.dumps(summary))
    else:
        print(_stats_table(result.stats), file=sys.stderr)
        if result.error is not None:
            print(f"mlrecon: {result.error}", file=sys.stderr)
        if result.stopped:
            print(
                f"mlrecon: interrupted by signal {signals.received}; the recording is closed", file=sys.stderr
            )
        print(f"mlrecon: {result.messages} messages in {wall:.2f} s")
        if output is not None:
            print(f"mlrecon: recorded to {output}")
        if args.rrd is not None:
            print(f"mlrecon: Rerun log in {args.rrd}")
        for stage, files in result.files.items():
            for f in files:
                print(f"mlrecon: stage {stage!r} wrote {f}")
        if code == 0 and output is not None and input_path is not None:
            _print_truth_report(output, input_path, result.files)
        if output is not None:
            volumes = [f for fs in result.files.values() for f in fs if str(f).endswith((".nrrd", ".mha"))]
            if volumes:
                print(
                    f"mlrecon: look at it with `mlrecon view {output}` (Rerun), `mlrecon inspect {output}`,"
                )
                covs = [v for v in volumes if ".coverage." in v]
                main_vol = next((v for v in volumes if v not in covs), volumes[0])
                hits = f" (hit counts: {covs[0]})" if covs else ""
                print(f"mlrecon: or open {main_vol} in 3D Slicer{hits}")
            else:
                print(f"mlrecon: look at it with `mlrecon view {output}` (Rerun)", end="")
                print(f" or `mlrecon inspect {output}`")
    return code


def _print_truth_report(output: Path, input_path: Path, files: dict[str, list[str]]) -> None:
    """On a recording with ground truth (simulated), print pose and reconstruction metrics."""
    from mlrecon.cli import run_report
    from mlrecon.io.volume_io import coverage_path

    for line in run_report.format_pose_report(run_report.pose_report(output, input_path)):
        print(line)
    for stage_files in files.values():
        for f in stage_files:
            if f.endswith((".nrrd", ".mha")) and ".coverage." not in f:
                vol = Path(f)
                cov = coverage_path(vol)
                coverage = cov if str(cov) in stage_files else None
                rows = run_report.volume_report(vol, input_path, coverage)
                if rows is not None:
                    for line in run_report.format_volume_report(rows, within_sweep=coverage is not None):
                        print(line)
