"""Hypothesis fuzzing of the decoders and the reader: a few hundred cases (10,000 in `bench fuzz`)."""

from __future__ import annotations

from pathlib import Path

from mlrecon.cli.bench import load

fuzz = load("fuzz")


def test_decoders_never_raise_anything_but_decode_error() -> None:
    result = fuzz.fuzz_decoders(300)
    assert result["cases"] == 300
    assert result["unhandled"] == 0, result["failures"]
    assert result["decode_error"] > 0 and result["decoded"] > 0  # both outcomes exercised


def test_reader_survives_mutated_recordings(tmp_path: Path) -> None:
    result = fuzz.fuzz_reader(300, workdir=tmp_path)
    assert result["cases"] == 300
    assert result["unhandled"] == 0 and result["slow"] == 0, result["failures"]
    assert result["user_error"] > 0 and result["read_with_warnings"] > 0 and result["messages_recovered"] > 0
