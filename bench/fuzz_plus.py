"""Fuzz the PLUS sequence-file parser (MetaImage and NRRD): random and mutated headers and data.

Allowed outcome per case: a parsed sequence whose accessors work, or one one-line ``UserError``. Anything
else is a failure. 10,000 cases by default (``--quick``: 1,000; ``-o cases=N``, ``-o seed=S``). There is no
baseline to compare with; the report gives the failure count and the cases per second.
"""

from __future__ import annotations

from typing import Any

from mlrecon.io.plus_fuzz import fuzz_sequence_parser


def run(options: dict[str, Any]) -> dict[str, Any]:
    cases = int(options.get("cases", 1000 if options.get("quick") else 10_000))
    seed = int(options.get("seed", 0))
    r = fuzz_sequence_parser(cases, seed)
    return {"name": "fuzz_plus", **r, "ok": r["failures"] == 0}
