"""--set overrides: params and top-level settings, validated like the file, errors naming the argument."""

from __future__ import annotations

from pathlib import Path

from test_graph_validation import GOOD, REG, write

from mlrecon.runtime.validate import check, load


def test_set_param_and_setting(tmp_path: Path, monkeypatch: object) -> None:
    g = load(
        write(tmp_path, GOOD), ["cam.rate=60", "track.iters=7", "probe.mesh=other.stl", "seed=9"], stages=REG
    )
    assert g.node("cam").params["rate"] == 60.0 and isinstance(g.node("cam").params["rate"], float)
    assert g.node("track").params["iters"] == 7
    # command-line paths resolve against the working directory, file paths against the file's folder
    assert g.settings["probe"]["mesh"] == str((Path.cwd() / "other.stl").resolve())
    assert g.seed == 9


def test_set_path_param_resolves_against_cwd(tmp_path: Path) -> None:
    g = load(write(tmp_path, GOOD), ["track.model=/abs/m.onnx"], stages=REG)
    assert g.node("track").params["model"] == "/abs/m.onnx"


def test_set_errors_name_the_argument(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD)
    g, probs = check(
        path, ["cam.rate=fast", "cam.ratee=3", "nosuch.x=1", "track.iters", "cam.mode=[1,"], stages=REG
    )
    assert g is None
    msgs = {p.loc.file: p.message for p in probs}
    assert "expected float, got str 'fast'" in msgs["--set cam.rate=fast"]
    assert (
        "no param 'ratee'" in msgs["--set cam.ratee=3"] and "did you mean rate" in msgs["--set cam.ratee=3"]
    )
    assert "no stage or setting named 'nosuch'" in msgs["--set nosuch.x=1"]
    assert "STAGE.PARAM=VALUE" in msgs["--set track.iters"]
    assert "YAML" in msgs["--set cam.mode=[1,"]
    assert all(p.loc.line == 0 for p in probs)
    assert str(probs[0]).startswith("--set ")


def test_set_out_of_range_and_setting_shape(tmp_path: Path) -> None:
    g, probs = check(write(tmp_path, GOOD), ["cam.rate=500", "seed=-3"], stages=REG)
    assert g is None
    msgs = {p.loc.file: p.message for p in probs}
    assert "at most 100.0" in msgs["--set cam.rate=500"]
    assert "non-negative integer" in msgs["--set seed=-3"]


def test_set_cannot_smuggle_tags(tmp_path: Path) -> None:
    g, probs = check(write(tmp_path, GOOD), ["cam.mode=!!python/object/apply:os.system [ls]"], stages=REG)
    assert g is None and "not allowed" in probs[0].message
