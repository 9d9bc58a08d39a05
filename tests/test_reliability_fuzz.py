"""``mlrecon bench fuzz_all`` itself: every campaign runs, is counted and reports zero unhandled cases
(a few dozen cases here; the 10,000-case result is in docs/reliability.md)."""

from __future__ import annotations

import json

import pytest

from mlrecon.cli import main

CAMPAIGNS = {"mcap_decoders", "mcap_reader", "graph_loader", "plus_sequence"}


def test_fuzz_all_runs_every_campaign(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "fuzz_all", "--json", "-o", "cases=25"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert set(r["campaigns"]) == CAMPAIGNS
    for name, c in r["campaigns"].items():
        assert c["cases"] == 25 and c["unhandled"] == 0 and c["seconds"] >= 0, (name, c)
    assert r["ok"] is True and r["unhandled_total"] == 0 and r["cases_per_campaign"] == 25


def test_fuzz_all_only_and_unknown(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "fuzz_all", "--json", "-o", "cases=10", "-o", "only=graph_loader"]) == 0
    assert set(json.loads(capsys.readouterr().out)["campaigns"]) == {"graph_loader"}
    assert main(["bench", "fuzz_all", "--json", "-o", "only=nope"]) == 2
    assert "-o only=nope: unknown campaign" in capsys.readouterr().err
