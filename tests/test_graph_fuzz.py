"""Property test: the graph loader returns a graph or problems for any YAML-ish text, never raises.

300 cases in the suite; ``MLRECON_FUZZ_CASES=10000 pytest tests/test_graph_fuzz.py`` runs a long campaign.
"""

from __future__ import annotations

import os
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_graph_validation import GOOD, REG

from mlrecon.runtime.graph import Problem, load_text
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
    "&x ",
    "*x",
    "!!python/object ",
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

texts = st.one_of(
    st.lists(st.sampled_from(TOKENS), max_size=40).map("".join),
    st.text(max_size=200),
    st.builds(
        lambda i, j, junk: GOOD[:i] + junk + GOOD[j:],
        st.integers(0, len(GOOD)),
        st.integers(0, len(GOOD)),
        st.lists(st.sampled_from(TOKENS), max_size=5).map("".join),
    ),
)


@settings(
    max_examples=int(os.environ.get("MLRECON_FUZZ_CASES", "300")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    texts,
    st.lists(st.sampled_from(["cam.rate=5", "x=1", "cam.rate=[", "seed=2", "probe.mesh=a"]), max_size=2),
)
def test_loader_never_raises(text: str, sets: list[str]) -> None:
    spec, problems = load_text(text, "fuzz.yaml", Path("/tmp"))
    assert all(isinstance(p, Problem) for p in problems)
    if spec is None:
        assert problems
        return
    problems = problems + apply_sets(spec, sets)
    graph, more = validate_spec(spec, None, REG)
    assert (graph is None) == bool(more)
    for p in problems + more:
        assert p.loc.file in ("fuzz.yaml",) or p.loc.file.startswith("--set ")
        assert isinstance(p.message, str) and p.message
