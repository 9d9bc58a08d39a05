"""Property test: the graph loader returns a graph or problems for any YAML-ish text, never raises.

300 cases per registry in the suite (the test registry with ``GOOD`` as the spliced seed, and the
built-in registry with :data:`mlrecon.runtime.graph_fuzz.DEFAULT_GRAPH`);
``MLRECON_FUZZ_CASES=10000 pytest tests/test_graph_fuzz.py`` or ``mlrecon bench fuzz_all`` runs a long
campaign. The strategy and the check live in :mod:`mlrecon.runtime.graph_fuzz`.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_graph_validation import GOOD, REG

from mlrecon.runtime.graph_fuzz import SETS, check_graph_text, fuzz_loader, graph_texts

CASES = int(os.environ.get("MLRECON_FUZZ_CASES", "300"))


@settings(max_examples=CASES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph_texts(GOOD), st.lists(st.sampled_from(SETS), max_size=2))
def test_loader_never_raises(text: str, sets: list[str]) -> None:
    assert check_graph_text(text, sets, REG) is None


def test_loader_campaign_on_builtin_stages() -> None:
    r = fuzz_loader(CASES)
    assert r["cases"] == CASES and r["unhandled"] == 0, r["failures"]
    assert r["graphs"] > 0 and r["with_problems"] > 0  # the campaign reaches both outcomes


def test_check_reports_a_misbehaving_loader(monkeypatch: object) -> None:
    import mlrecon.runtime.graph_fuzz as gf

    def boom(*_a: object, **_k: object) -> None:
        raise RuntimeError("boom")

    monkeypatch.setattr(gf, "validate_spec", boom)  # type: ignore[attr-defined]
    err = check_graph_text(gf.DEFAULT_GRAPH, [])
    assert err is not None and "RuntimeError: boom" in err
