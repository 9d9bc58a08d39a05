"""Every fuzz campaign of the project, 10,000 cases each (quick: 500): zero unhandled exceptions expected.

Campaigns (the helpers are imported from their owners, not copied):

* ``mcap_decoders``: ``bench/fuzz.py`` :func:`fuzz_decoders` (protobuf payload decoders, every schema).
* ``mcap_reader``: ``bench/fuzz.py`` :func:`fuzz_reader` (mutated recordings opened, replayed, inspected).
* ``graph_loader``: :func:`mlrecon.runtime.graph_fuzz.fuzz_loader` (graph texts loaded, ``--set`` and
  validated against the built-in registry).
* ``plus_sequence``: :func:`mlrecon.io.plus_fuzz.fuzz_sequence_parser` (MetaImage / NRRD sequence files).

Options: ``cases`` (per campaign), ``only`` (comma-separated campaign names). The result has, per campaign,
``cases``, ``unhandled`` (exceptions other than the allowed one-sentence errors, plus cases slower than
5 s where the campaign times them), ``seconds`` and the campaign's own counts; ``ok`` is true when every
campaign has zero unhandled. There is no baseline: the number that matters is the unhandled count.
"""

from __future__ import annotations

import importlib.util
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from mlrecon.io.plus_fuzz import fuzz_sequence_parser
from mlrecon.runtime.graph_fuzz import fuzz_loader


def _bench_module(name: str) -> ModuleType:
    path = Path(__file__).resolve().with_name(f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"mlrecon_bench_{name}", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _decoders(cases: int) -> dict[str, Any]:
    r = _bench_module("fuzz").fuzz_decoders(cases)
    return {**r, "unhandled": r["unhandled"] + r["slow"]}


def _reader(cases: int) -> dict[str, Any]:
    r = _bench_module("fuzz").fuzz_reader(cases)
    return {**r, "unhandled": r["unhandled"] + r["slow"]}


def _graph(cases: int) -> dict[str, Any]:
    return fuzz_loader(cases)


def _plus(cases: int) -> dict[str, Any]:
    r = dict(fuzz_sequence_parser(cases, seed=0))
    r["unhandled"] = r.pop("failures")
    r["failures"] = r.pop("examples")
    return r


CAMPAIGNS: dict[str, Callable[[int], dict[str, Any]]] = {
    "mcap_decoders": _decoders,
    "mcap_reader": _reader,
    "graph_loader": _graph,
    "plus_sequence": _plus,
}


def run(options: dict[str, Any]) -> dict[str, Any]:
    """Run the chosen campaigns; one JSON-able dict with per-campaign counts and ``ok``."""
    cases = int(options.get("cases", 500 if options.get("quick") else 10_000))
    only = [c for c in str(options.get("only", "")).split(",") if c] or list(CAMPAIGNS)
    unknown = [c for c in only if c not in CAMPAIGNS]
    if unknown:
        from mlrecon.errors import UserError

        raise UserError(f"-o only={','.join(unknown)}: unknown campaign; choose from {', '.join(CAMPAIGNS)}")
    results: dict[str, Any] = {}
    for name in only:
        t0 = time.perf_counter()
        r = CAMPAIGNS[name](cases)
        results[name] = {**r, "seconds": round(time.perf_counter() - t0, 2)}
    total = sum(int(r["unhandled"]) for r in results.values())
    return {
        "ok": total == 0,
        "cases_per_campaign": cases,
        "unhandled_total": total,
        "campaigns": results,
    }
