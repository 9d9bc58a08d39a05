"""``mlrecon validate PIPELINE [--input REC.mcap] [--set ...] [--json]``: print every problem of a graph
file with file, line and column; exit 1 if there is any."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("pipeline", type=Path, help="graph file")
    p.add_argument(
        "--input",
        "-i",
        type=Path,
        default=None,
        metavar="REC.mcap",
        help="recording the graph will run on: inputs no stage writes must be in it, with the right "
        "type (without it such inputs are assumed to come from a recording)",
    )
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="STAGE.PARAM=VALUE",
        help="override a param or a top-level setting, checked the same way (repeatable)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    from mlrecon.runtime.channels import recording_channels
    from mlrecon.runtime.validate import check

    rec = recording_channels(args.input) if args.input is not None else None
    graph, problems = check(args.pipeline, args.sets, rec)
    external: list[str] = []
    if graph is not None:
        external = sorted({ch for n in graph.nodes for ch in n.inputs.values() if ch not in graph.writers})
    if args.json:
        print(
            json.dumps(
                {
                    "file": str(args.pipeline),
                    "ok": graph is not None,
                    "problems": [p.to_json() for p in problems],
                    "stages": [n.name for n in graph.nodes] if graph else [],
                    "from_recording": external,
                }
            )
        )
    else:
        for prob in problems:
            print(str(prob))
        if graph is not None:
            print(
                f"{args.pipeline}: ok, {len(graph.nodes)} stages"
                + (f"; reads from the recording: {', '.join(external)}" if external else "")
            )
        else:
            print(f"{args.pipeline}: {len(problems)} problem(s)", file=sys.stderr)
    return 0 if graph is not None else 1
