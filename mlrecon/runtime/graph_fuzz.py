"""Fuzzing the graph loader: any YAML-ish text gives a graph or a list of problems, never an exception.

:func:`graph_texts` is a hypothesis strategy for graph-file texts (token soups, arbitrary text, and a valid
graph with a span replaced by tokens); :func:`check_graph_text` loads one text (plus ``--set`` arguments)
through :func:`mlrecon.runtime.graph.load_text`, :func:`mlrecon.runtime.validate.apply_sets` and
:func:`mlrecon.runtime.validate.validate_spec` and says what went wrong, if anything;
:func:`fuzz_loader` runs a campaign. ``tests/test_graph_fuzz.py`` (a few hundred cases) and
``bench/fuzz_all.py`` (10,000) use them.
"""

from __future__ import annotations

import time
import traceback
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from mlrecon.runtime.graph import Problem, load_text
from mlrecon.runtime.stage import Stage
from mlrecon.runtime.validate import apply_sets, validate_spec

TOKENS = [
    "stages:",
    "  - ",
    "name: ",
    "uses: ",
    "inputs: ",
    "outputs: ",
    "params: ",
    "{",
    "}",
    "[",
    "]",
    ":",
    ",",
    "\n",
    "    ",
    "/a",
    "/camera/color",
    "test.cam",
    "test.track",
    "test.check",
    "util.passthrough",
    "source.synthetic",
    "sink.mcap",
    "path: ",
    "../x.mcap",
    "&x ",
    "*x",
    "!!python/object ",
    "!!python/object/apply:os.system ",
    "!!str ",
    "<<: ",
    "'",
    '"',
    "-",
    "1e999",
    "null",
    "~",
    "true",
    "seed: ",
    "probe: ",
    "mesh: ",
    "record: ",
    "cadence: ",
    "policy: ",
    "queue: ",
    "on_error: ",
    "skip",
    "\t",
    "#",
    "%YAML 1.1\n",
    "---\n",
    "...\n",
    "? ",
    "|\n",
    ">\n",
    "\x00",
]
"""Fragments the token-soup texts are made of: YAML syntax, graph keys, stage types, hostile tags."""

SETS = ["cam.rate=5", "x=1", "cam.rate=[", "seed=2", "probe.mesh=a", "src.rate_hz=1e999", "p.in=!!python/x"]
"""``--set`` arguments drawn beside each text."""

DEFAULT_GRAPH = """\
seed: 3
record: all
stages:
  - name: src
    uses: source.synthetic
    outputs: {color: /camera/color, value: /v}
    params: {rate_hz: 10, duration_s: 1, width: 8, height: 6}
  - name: p
    uses: util.passthrough
    inputs: {in: /camera/color}
    outputs: {out: /copy}
    policy: {in: latest}
    on_error: skip
  - name: save
    uses: sink.mcap
    inputs: {a: /copy, b: /v}
    params: {path: out/x.mcap}
"""
"""A valid graph of built-in stages, the seed of the spliced texts when none is given."""


def graph_texts(seed_text: str = DEFAULT_GRAPH) -> st.SearchStrategy[str]:
    """Hypothesis strategy: graph-file texts, a third each soup, free text and ``seed_text`` spliced.

    Parameters
    ----------
    seed_text : str
        A valid graph file; spliced texts are ``seed_text[:i] + tokens + seed_text[j:]``.
    """
    return st.one_of(
        st.lists(st.sampled_from(TOKENS), max_size=40).map("".join),
        st.text(max_size=200),
        st.builds(
            lambda i, j, junk: seed_text[:i] + junk + seed_text[j:],
            st.integers(0, len(seed_text)),
            st.integers(0, len(seed_text)),
            st.lists(st.sampled_from(TOKENS), max_size=5).map("".join),
        ),
    )


def check_graph_text(
    text: str, sets: list[str], stages: dict[str, type[Stage]] | None = None, file: str = "fuzz.yaml"
) -> str | None:
    """Load, ``--set`` and validate one text; None when the loader behaved, else what went wrong.

    See :func:`classify_graph_text` for what behaving means.
    """
    outcome, err = classify_graph_text(text, sets, stages, file)
    return err if outcome == "unhandled" else None


def classify_graph_text(
    text: str, sets: list[str], stages: dict[str, type[Stage]] | None = None, file: str = "fuzz.yaml"
) -> tuple[str, str | None]:
    """Load, ``--set`` and validate one text: ``("graph" | "problems", None)`` or ``("unhandled", why)``.

    Behaving means: no exception; every problem is a :class:`Problem` with a non-empty one-line message
    located in ``file`` or in a ``--set`` argument; a graph comes back exactly when there is no problem.

    Parameters
    ----------
    text : str
        Graph-file text.
    sets : list of str
        ``STAGE.PARAM=VALUE`` arguments applied after loading.
    stages : dict, optional
        Registry to validate against (default: the built-in registry).
    """
    try:
        spec, problems = load_text(text, file, Path("/nonexistent-fuzz-dir"))
        if not all(isinstance(p, Problem) for p in problems):
            return "unhandled", "load_text returned something that is not a Problem"
        if spec is None:
            return ("problems", None) if problems else ("unhandled", "no graph and no problem")
        problems = problems + apply_sets(spec, sets)
        graph, more = validate_spec(spec, None, stages)
        if (graph is None) != bool(more):
            return "unhandled", f"validate_spec returned graph={graph is not None} with {len(more)} problems"
        for p in problems + more:
            if not (p.loc.file == file or p.loc.file.startswith("--set ")):
                return "unhandled", f"problem located in {p.loc.file!r}: {p}"
            if not isinstance(p.message, str) or not p.message or "\n" in p.message:
                return "unhandled", f"problem message is not one line: {p.message!r}"
    except Exception:  # noqa: BLE001 - any exception is the finding
        return "unhandled", traceback.format_exc(limit=3)
    return ("problems" if problems else "graph"), None


def fuzz_loader(
    cases: int, stages: dict[str, type[Stage]] | None = None, seed_text: str = DEFAULT_GRAPH
) -> dict[str, Any]:
    """Run ``cases`` loader cases (derandomized hypothesis); counts and the first failures.

    Returns
    -------
    dict
        ``cases``, ``graphs`` (valid graphs), ``with_problems``, ``unhandled``, ``max_case_s``,
        ``failures`` (up to 5 ``"text: traceback"`` strings).
    """
    counts = {"cases": 0, "graphs": 0, "with_problems": 0, "unhandled": 0}
    failures: list[str] = []
    max_s = 0.0

    @settings(  # type: ignore[misc]
        max_examples=cases,
        deadline=None,
        database=None,
        derandomize=True,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(graph_texts(seed_text), st.lists(st.sampled_from(SETS), max_size=2))
    def case(text: str, sets: list[str]) -> None:
        nonlocal max_s
        counts["cases"] += 1
        t0 = time.perf_counter()
        outcome, err = classify_graph_text(text, sets, stages)
        max_s = max(max_s, time.perf_counter() - t0)
        counts[{"graph": "graphs", "problems": "with_problems"}.get(outcome, "unhandled")] += 1
        if err is not None and len(failures) < 5:
            failures.append(f"{text[:200]!r} {sets!r}: {err}")

    case()
    return {**counts, "max_case_s": max_s, "failures": failures}
