"""``mlrecon stages [TYPE] [--json]``: the registered stage types with their ports (message types as schema
names) and params (type, default, doc, bounds)."""

from __future__ import annotations

import argparse
import json
import sys

from mlrecon.errors import UserError
from mlrecon.runtime.graph import closest


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("type", nargs="?", default=None, help="show only this stage type")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    from mlrecon.runtime.describe import describe_registry
    from mlrecon.runtime.stage import REGISTRY_ERRORS, registry

    reg = registry()
    for err in REGISTRY_ERRORS:
        print(f"mlrecon: warning: {err}", file=sys.stderr)
    if args.type is not None and args.type not in reg:
        raise UserError(f"no stage type {args.type!r}{closest(args.type, sorted(reg))}")
    info = describe_registry(reg)
    if args.type is not None:
        info = {args.type: info[args.type]}
    if args.json:
        print(json.dumps({"stages": info, "errors": list(REGISTRY_ERRORS)}))
        return 0
    for name, d in info.items():
        print(f"{name}  ({d['class']})")
        if d["doc"]:
            print(f"    {d['doc']}")
        for port, p in d["inputs"].items():
            extra = ", ".join(
                x
                for x in (
                    f"policy {p['policy']}",
                    f"queue {p['queue']}",
                    f"cadence {p['cadence_hz']} Hz" if p["cadence_hz"] else "",
                    "optional" if p["optional"] else "",
                    "feedback" if p["feedback"] else "",
                )
                if x
            )
            print(f"    in  {port:14s} {p['schema']:28s} {extra}")
        if d["variadic_inputs"] is not None:
            print(f"    in  {'<any name>':14s} {d['variadic_inputs']['schema']}")
        for port, p in d["outputs"].items():
            print(f"    out {port:14s} {p['schema']}")
        for pname, p in d["params"].items():
            default = "REQUIRED" if p["required"] else json.dumps(p["default"])
            bounds = ""
            if p["min"] is not None or p["max"] is not None:
                lo = p["min"] if p["min"] is not None else ""
                hi = p["max"] if p["max"] is not None else ""
                bounds = f" [{lo}..{hi}]"
            if p["choices"]:
                bounds += f" one of {p['choices']}"
            print(f"    param {pname:12s} {p['type']:6s} = {default}{bounds}  {p['doc']}")
        print()
    return 0
