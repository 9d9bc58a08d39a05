"""``mlrecon bench [NAME] [--json]``: benchmarks, reported as ratios measured in one run.

Benchmarks live in the repository's top-level ``bench/`` folder, one module a benchmark
(``bench/<name>.py``) with ``run(options: dict) -> dict`` returning a JSON-able result and a one-line
module docstring. They are not tests: the machine is shared and noisy, so each reports ours against a
baseline measured on the same input in the same run.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

from mlrecon.errors import UserError

BENCH_DIR = Path(__file__).resolve().parents[2] / "bench"


def available() -> dict[str, Path]:
    if not BENCH_DIR.is_dir():
        return {}
    return {p.stem: p for p in sorted(BENCH_DIR.glob("*.py")) if not p.stem.startswith("_")}


def load_path(path: Path) -> ModuleType:
    """Import a module of ``bench/`` by its path (the folder is not a package); benches share helpers
    (``bench/_*.py``, not listed as benchmarks) through it."""
    spec = importlib.util.spec_from_file_location(f"mlrecon_bench_{path.stem}", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def load(name: str) -> ModuleType:
    benches = available()
    if name not in benches:
        raise UserError(f"no benchmark named {name!r}; available: {', '.join(benches) or 'none'}")
    return load_path(benches[name])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", nargs="?", help="benchmark to run (omit to list them)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--quick", action="store_true", help="smaller inputs, for a smoke run")
    p.add_argument(
        "--option",
        "-o",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="benchmark-specific option (repeatable)",
    )


def run(args: argparse.Namespace) -> int:
    if args.name is None:
        for name in available():
            doc = (load(name).__doc__ or "").strip().splitlines()
            print(f"{name:12s} {doc[0] if doc else ''}")
        return 0
    options: dict[str, object] = {"quick": args.quick}
    for kv in args.option:
        if "=" not in kv:
            raise UserError(f"--option {kv!r} is not KEY=VALUE")
        k, v = kv.split("=", 1)
        options[k] = v
    mod = load(args.name)
    if not args.json:
        print(f"bench {args.name}: running...", file=sys.stderr)
    result = mod.run(options)
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0
