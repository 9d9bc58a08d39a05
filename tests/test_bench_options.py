"""A bad ``-o KEY=VALUE`` option of ``mlrecon bench``: one sentence naming it, exit 2, no traceback."""

from __future__ import annotations

import pytest

from mlrecon.cli import main


@pytest.mark.parametrize(
    ("bench", "option", "said"),
    [
        ("segment", "phantoms=D", "option phantoms"),
        ("table1", "modes=zigzag", "option modes=zigzag"),
        ("track", "mode=nope", "mode must be speed, accuracy or recovery"),
    ],
)
def test_a_bad_bench_option_is_one_sentence(bench: str, option: str, said: str, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["bench", bench, "--json", "-o", option]) == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err
    assert len([line for line in err.splitlines() if line.strip()]) == 1, err
