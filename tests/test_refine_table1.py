"""bench table1: recordings and chain outputs are reused from the workdir; the in-process offline variant
scores the same poses as the chain's own refine stage."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from mlrecon.cli.bench import BENCH_DIR, load_path
from mlrecon.refine.inference import DEFAULT_MODEL

table1 = load_path(BENCH_DIR / "table1.py")


def test_table1_reuses_recordings_and_chain_outputs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if not DEFAULT_MODEL.is_file():
        pytest.skip("shipped model absent")
    calls: list[str] = []
    real = table1._cli

    def counting(args: list[str]) -> None:
        calls.append(args[0])
        real(args)

    monkeypatch.setattr(table1, "_cli", counting)
    opts: dict[str, Any] = {
        "workdir": str(tmp_path),
        "seeds": 1,
        "seconds": 3.0,
        "resolution": "640x480",
        "modes": "linear",
        "variants": "offline,median15",
    }
    first = table1.run(opts)
    assert calls == ["simulate", "run"]
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == ["linear_0_3s.mcap", "linear_0_3s_out.mcap"]
    second = table1.run({**opts, "chain": "reuse"})
    assert calls == ["simulate", "run"]  # nothing simulated or run again
    assert second["rows"] == first["rows"]
    third = table1.run(opts)  # the chain reruns on the kept recording
    assert calls == ["simulate", "run", "run"]
    assert third["rows"]["linear/tracked"] == first["rows"]["linear/tracked"]  # replay is deterministic
    rows = first["rows"]
    assert rows["linear/tracked"]["missing_pct"][0] < 50  # the chain tracked the probe
    # the in-process offline refinement is what the chain's refine stage wrote
    for k in ("APE_mm", "MD_mm", "ARE_deg", "missing_pct"):
        assert rows["linear/offline"][k] == pytest.approx(rows["linear/refined"][k], rel=1e-9, abs=1e-12)
    assert set(rows) == {"linear/refined", "linear/tracked", "linear/offline", "linear/median15"}


def test_table1_bad_options_are_value_errors() -> None:
    with pytest.raises(ValueError, match="variants: unknown nope"):
        table1.run({"variants": "nope"})
    with pytest.raises(ValueError, match="chain=again"):
        table1.run({"chain": "again"})
    with pytest.raises(ValueError, match="modes=zigzag"):
        table1.run({"modes": "zigzag"})
