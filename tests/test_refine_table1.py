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


def _kept(path: Path, **scene: str) -> Path:
    """A kept recording: the ``scene`` metadata of a simulated scan (and one message)."""
    from mlrecon.io.mcap_io import Recorder
    from mlrecon.runtime.messages import Scalar

    with Recorder(path) as rec:
        rec.add_metadata("scene", scene)
        rec.write("/truth/us_lag", 0, Scalar(0.03, "s"))
    return path


def test_kept_recording_of_another_scan_is_simulated_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pipeline = load_path(BENCH_DIR / "_pipeline.py")
    scene = {
        "mode": "linear",
        "seed": "0",
        "seconds": "3.0",
        "resolution": "320x240",
        "phantom": "A",
        "faults": "",
    }
    rec = _kept(tmp_path / "linear_0.mcap", **scene)
    assert pipeline.recording_mismatch(rec, mode="linear", seed=0, seconds=3, resolution="320x240") == ""
    why = pipeline.recording_mismatch(rec, mode="linear", seed=0, seconds=12.5, resolution="640x480")
    assert "seconds=3.0 (wanted 12.5)" in why and "resolution=320x240 (wanted 640x480)" in why
    calls: list[list[str]] = []

    def fake_cli(args: list[str]) -> None:  # "simulates" by writing the scan asked for
        calls.append(args)
        out = Path(args[args.index("--out") + 1])
        _kept(out, **{**scene, "seconds": args[args.index("--seconds") + 1], "resolution": "640x480"})

    monkeypatch.setattr(table1, "_cli", fake_cli)
    table1._simulate(rec, "linear", 3.0, 0, "320x240")  # the very scan: kept
    assert calls == []
    table1._simulate(rec, "linear", 12.5, 0, "640x480")  # another length: simulated again
    assert len(calls) == 1 and pipeline.recording_mismatch(rec, seconds=12.5, resolution="640x480") == ""
    assert pipeline.recording_mismatch(_kept(tmp_path / "x.mcap"), seed=0).endswith("seed=None (wanted 0)")


def test_bench_track_refuses_given_recordings_of_another_scan(tmp_path: Path) -> None:
    track = load_path(BENCH_DIR / "track.py")
    _kept(tmp_path / "linear_5.mcap", mode="linear", seed="5", seconds="6.0", resolution="640x480", faults="")
    opts = {"recordings": str(tmp_path)}
    given = track._pipeline.given_recording  # the lookup bench track uses
    assert given(opts, "linear_5", mode="linear", seed=5, seconds=6.0) == tmp_path / "linear_5.mcap"
    assert given(opts, "linear_6", mode="linear", seed=6, seconds=6.0) is None  # absent: simulated
    with pytest.raises(ValueError, match=r"seconds=6.0 \(wanted 10.0\)"):
        given(opts, "linear_5", mode="linear", seed=5, seconds=10.0)
