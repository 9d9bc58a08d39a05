"""``mlrecon train-refiner`` and ``mlrecon bench refine``: bad input, a tiny training run, bench JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mlrecon.cli import main
from mlrecon.refine.inference import DEFAULT_MODEL


@pytest.mark.parametrize(
    "args, words",
    [
        (["--epochs", "0"], "--epochs"),
        (["--out", "model.txt"], ".onnx"),
        (["--out", "/nonexistent-folder/m.onnx"], "does not exist"),
        (["--lr", "-1"], "--lr"),
    ],
)
def test_train_refiner_bad_input_is_one_sentence(args: list[str], words: str, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["train-refiner", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and err.startswith("mlrecon: ") and "Traceback" not in err


def test_train_refiner_tiny_run_writes_a_working_model(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("torch")
    from mlrecon.refine.inference import OnnxRefiner

    out = tmp_path / "tiny.onnx"
    args = ["train-refiner", "--epochs", "2", "--scans", "4", "--window", "64", "--batch", "4"]
    assert main([*args, "--channels", "8", "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["onnx"] == str(out) and out.is_file()
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["train_config"]["epochs"] == 2 and meta["loss_weights"]["l1"] == 5.0
    s1, s2 = OnnxRefiner(out).run_normalised(np.zeros((9, 50)))
    assert s1.shape == s2.shape == (9, 50)


def test_shipped_model_metadata_matches_the_cli_defaults() -> None:
    if not DEFAULT_MODEL.is_file():
        pytest.skip("shipped model absent")
    from mlrecon.refine.train import TrainConfig

    meta = json.loads(DEFAULT_MODEL.with_suffix(".json").read_text())
    cfg = TrainConfig()
    assert meta["train_config"] == {k: getattr(cfg, k) for k in meta["train_config"]}
    assert DEFAULT_MODEL.stat().st_size < 4_000_000


def test_bench_refine_quick_json_shape(capsys) -> None:  # type: ignore[no-untyped-def]
    if not DEFAULT_MODEL.is_file():
        pytest.skip("shipped model absent")
    assert main(["bench", "refine", "--quick", "--json", "-o", "trials=2", "-o", "seconds=12"]) == 0
    res = json.loads(capsys.readouterr().out)
    rows = res["rows"]
    for name in ("raw", "kalman", "mean", "median", "one_euro", "refiner_s1", "refiner_s1s2"):
        assert set(rows[name]) >= {"APE_mm", "ARE_deg", "MD_mm", "MRE_deg"}
        assert all(len(v) == 2 and np.isfinite(v[0]) for v in rows[name].values())
    assert res["timing"]["refiner_over_median"] > 0
