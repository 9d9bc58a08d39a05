"""``mlrecon graph PIPELINE [--format mermaid|dot]``: draw a pipeline graph (stages as boxes, channels as
labelled edges; channels no stage writes come from the recording)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mlrecon.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("pipeline", type=Path, help="graph file")
    p.add_argument("--format", choices=("mermaid", "dot"), default="mermaid", help="output language")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="STAGE.PARAM=VALUE")


def run(args: argparse.Namespace) -> int:
    from mlrecon.runtime.render_graph import to_dot, to_mermaid
    from mlrecon.runtime.validate import check

    graph, problems = check(args.pipeline, args.sets, None)
    if graph is None:
        for prob in problems:
            print(str(prob), file=sys.stderr)
        raise UserError(
            f"{args.pipeline}: {len(problems)} problem(s); fix them with 'mlrecon validate' first"
        )
    print(to_mermaid(graph) if args.format == "mermaid" else to_dot(graph))
    return 0
