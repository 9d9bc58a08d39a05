"""``mlrecon view REC.mcap [--rrd FILE] [--topic T]... [--json]``: show a recording in Rerun.

Streams the file (log-time order, never loaded whole) into :class:`mlrecon.runtime.rerun_sink.RerunSink`:
a spawned viewer by default, or an ``.rrd`` file with ``--rrd``. Damaged parts are skipped with a warning.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from mlrecon.errors import UserError
from mlrecon.io.mcap_io import read, read_metadata
from mlrecon.io.mcap_recover import McapSource, RecordingWarning
from mlrecon.render.mesh import Mesh

GENERATED_MESH = "generated:make_linear_probe"


def recording_probe_mesh(
    recording: str | Path, override: str | Path | None = None
) -> tuple[Mesh | None, str]:
    """The probe mesh to draw for ``recording``: ``override`` (an STL in mm) if given, else the one its
    simulator ``scene`` metadata names (the generated default probe, or an STL that still exists).

    Returns
    -------
    mesh : Mesh or None
        In {P}, metres; None where the recording names no mesh that can be found.
    note : str
        Empty, or one sentence saying why no mesh is drawn.
    """
    from mlrecon.track.probe_model import probe_mesh_in_P

    if override is not None:
        if not Path(override).is_file():
            raise UserError(f"--probe-mesh: {override} is not a file (expected an STL of the probe in mm)")
        try:
            return probe_mesh_in_P(override), ""
        except Exception as e:  # a broken STL: one sentence
            raise UserError(f"--probe-mesh: {override} could not be read as an STL ({e})") from None
    try:
        scene = read_metadata(recording).get("scene", {})
    except Exception:  # a damaged summary: the stream itself is read with recovery below
        scene = {}
    source = scene.get("probe_mesh", "")
    frame = scene.get("probe_mesh_frame", "auto")
    if source == GENERATED_MESH:
        return probe_mesh_in_P(None), ""
    if source and Path(source).is_file():
        try:
            return probe_mesh_in_P(source, "as-is" if frame == "as-is" else "auto"), ""
        except Exception:
            return None, f"the probe mesh {source} named by the recording is unreadable; poses show as axes"
    if source:
        return None, f"the probe mesh {source} named by the recording is not there; poses show as axes"
    return None, ""


def view(
    recording: str | Path,
    *,
    rrd_path: str | Path | None = None,
    spawn: bool = False,
    topics: list[str] | None = None,
    progress: bool = False,
    probe_mesh: str | Path | None = None,
) -> dict[str, Any]:
    """Log a recording to Rerun.

    Parameters
    ----------
    recording : path
        The MCAP file.
    rrd_path : path, optional
        Write an ``.rrd`` file.
    spawn : bool
        Stream to a newly spawned viewer.
    topics : list of str, optional
        Only these channels.
    progress : bool
        Report progress on stderr for work longer than a second.
    probe_mesh : path, optional
        STL (mm) of the probe to draw at the poses; default the mesh the recording's metadata names.

    Returns
    -------
    dict
        ``{"recording", "rrd", "messages": {topic: n}, "not_shown": {topic: n}, "failed": {topic: {"count",
        "error"}}, "warnings": [...]}``.
    """
    from mlrecon.runtime.rerun_sink import RerunSink

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        src = McapSource(recording)
        if topics:
            known = {c.topic for c in src.channels.values()}
            missing = [t for t in topics if t not in known]
            if missing:
                have = ", ".join(sorted(known)) or "none"
                raise UserError(f"{src.path}: no channel {', '.join(missing)}; it has {have}")
        mesh, note = recording_probe_mesh(recording, probe_mesh)
        sink = RerunSink(spawn=spawn, rrd_path=rrd_path, application_id="mlrecon", probe_mesh=mesh)
        t0 = last = time.monotonic()
        n = 0
        shown = False
        try:
            for topic, t, payload in read(src, topics):
                sink.log(topic, t, payload)
                n += 1
                now = time.monotonic()
                if progress and now - last > 0.5 and now - t0 > 1.0:
                    last, shown = now, True
                    frac = src.chunks_opened / max(len(src.chunks), 1)
                    print(f"\rview: {100 * frac:5.1f} % ({n} messages)", end="", file=sys.stderr)
        finally:
            sink.close()
            if shown:
                print(file=sys.stderr)
    return {
        "recording": str(src.path),
        "rrd": str(rrd_path) if rrd_path is not None else None,
        "messages": dict(sorted(sink.counts.items())),
        "not_shown": dict(sorted(sink.skipped.items())),
        "failed": {t: {"count": n, "error": e} for t, (n, e) in sorted(sink.failed.items())},
        "warnings": list(src.report.warnings) + ([note] if note else []),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, metavar="REC.mcap", help="the MCAP recording")
    p.add_argument(
        "--rrd", type=Path, default=None, metavar="FILE", help="save to an .rrd file instead of spawning"
    )
    p.add_argument("--spawn", action="store_true", help="spawn a viewer even when --rrd is given")
    p.add_argument(
        "--topic", action="append", default=None, metavar="CHANNEL", help="only this channel (repeatable)"
    )
    p.add_argument(
        "--probe-mesh",
        type=Path,
        default=None,
        metavar="FILE.stl",
        help="probe mesh (mm) drawn at the poses (default: the one the recording's metadata names)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    spawn = args.spawn or args.rrd is None
    result = view(
        args.recording,
        rrd_path=args.rrd,
        spawn=spawn,
        topics=args.topic,
        progress=True,
        probe_mesh=args.probe_mesh,
    )
    for w in result["warnings"]:
        print(f"mlrecon: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(result))
    else:
        total = sum(result["messages"].values())
        where = f"wrote {result['rrd']}" if result["rrd"] else "sent to the Rerun viewer"
        print(f"{total} messages on {len(result['messages'])} channels {where}")
        for topic, k in result["not_shown"].items():
            print(f"  {topic}: {k} messages of a type Rerun cannot show", file=sys.stderr)
        for topic, f in result["failed"].items():
            print(f"  {topic}: {f['count']} messages Rerun rejected ({f['error']})", file=sys.stderr)
    return 0
