"""Alias of ``mlrecon bench fuzz``: every fuzz campaign, 10,000 cases each (same options and result).

The one implementation is ``bench/fuzz.py``; this name is kept for the command lines that used it.
"""

from __future__ import annotations

from typing import Any

from mlrecon.cli.bench import load


def run(options: dict[str, Any]) -> dict[str, Any]:
    """``bench/fuzz.py``'s :func:`run` with the same options."""
    result: dict[str, Any] = load("fuzz").run(options)
    return result
