"""The ``mlrecon`` command line (a contract: commands are added, never renamed).

Each command lives in its own module ``mlrecon.cli.<module>`` with two functions:
``add_arguments(parser: argparse.ArgumentParser) -> None`` and ``run(args: argparse.Namespace) -> int``.
Modules are imported only when their command runs, so ``mlrecon --help`` stays fast. A
:class:`mlrecon.errors.UserError` raised anywhere becomes one sentence on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help); "eval" and "calibrate" have subcommands.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("run", "run a pipeline graph on a recording, a simulated camera or live devices"),
    "validate": ("validate", "check a pipeline file and print every problem with line and column"),
    "graph": ("graph", "draw a pipeline graph as mermaid or dot"),
    "stages": ("stages", "list the registered stage types with ports and params"),
    "inspect": ("inspect", "summarise an MCAP recording: channels, counts, times, rates, digests"),
    "view": ("view", "show an MCAP recording in Rerun"),
    "simulate": ("simulate", "simulate an RGB-D + ultrasound recording with ground truth"),
    "import-plus": ("import_plus", "convert a PLUS sequence file (.igs.mha/.seq.mha/.nrrd) to MCAP"),
    "export-plus": ("export_plus", "convert an MCAP recording to a PLUS sequence file"),
    "compound": ("compound", "compound posed B-mode frames into a volume"),
    "train-refiner": ("train_refiner", "train the Pose Refiner and export it to ONNX"),
    "bench": ("bench", "run a benchmark and report ratios measured in one run"),
}
GROUPS: dict[str, dict[str, tuple[str, str]]] = {
    "calibrate": {
        "spatial": ("calibrate_spatial", "N-wire spatial calibration (image to probe)"),
        "temporal": ("calibrate_temporal", "temporal calibration (lag between streams)"),
    },
    "eval": {
        "poses": ("eval_poses", "pose accuracy of a channel against ground truth"),
        "volume": ("eval_volume", "reconstruction metrics of a volume against truth labels"),
    },
}


def _load(module: str):  # type: ignore[no-untyped-def]
    return importlib.import_module(f"mlrecon.cli.{module}")


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mlrecon", description="Markerless freehand 3D ultrasound.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Only the chosen command's module is imported; the others get a bare parser for --help listings.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == chosen:
            _load(module).add_arguments(p)
            p.set_defaults(_module=module)
    for group, subs in GROUPS.items():
        gp = sub.add_parser(group, help=f"{group}: {', '.join(subs)}")
        gsub = gp.add_subparsers(dest="subcommand", metavar="WHAT")
        for name, (module, help_) in subs.items():
            p = gsub.add_parser(name, help=help_, description=help_)
            if group == chosen:
                _load(module).add_arguments(p)
                p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    from mlrecon.errors import UserError

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    module = getattr(args, "_module", None)
    if module is None:
        parser.print_help()
        return 0 if not argv else 2
    try:
        return int(_load(module).run(args) or 0)
    except UserError as e:
        print(f"mlrecon: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("mlrecon: interrupted", file=sys.stderr)
        return 130
    except FileNotFoundError as e:
        print(f"mlrecon: {e.filename or e}: no such file", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
