"""The stage registry: built-in stages, the mlrecon.stages entry-point group, and `mlrecon stages`."""

from __future__ import annotations

import importlib.metadata
import json
from collections.abc import Iterator
from typing import Any

import pytest

from mlrecon.cli import main
from mlrecon.runtime import stage as stage_mod
from mlrecon.runtime.messages import Scalar
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage


class Echo(Stage):
    """A third-party stage, registered only through an entry point."""

    inputs = {"x": InputPort(Scalar, "a number")}
    outputs = {"y": OutputPort(Scalar, "the same number")}
    params = {"gain": Param(float, 1.0, "multiplier", min=0.0)}

    def process(self, port: str, log_time_ns: int, payload: Any) -> list[Out]:
        return [Out("y", log_time_ns, Scalar(payload.value * self.config["gain"]))]


@pytest.fixture
def fresh_registry(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    saved = stage_mod.registry()  # the built-in stages (modules import once per process)
    eps = [
        importlib.metadata.EntryPoint("thirdparty.echo", "test_graph_registry:Echo", "mlrecon.stages"),
        importlib.metadata.EntryPoint("thirdparty.broken", "no_such_module_xyz:Stage", "mlrecon.stages"),
    ]

    def fake(**kw: Any) -> list[importlib.metadata.EntryPoint]:
        return eps if kw.get("group") == "mlrecon.stages" else []

    monkeypatch.setattr(importlib.metadata, "entry_points", fake)
    monkeypatch.setattr(stage_mod, "_LOADED", False)
    monkeypatch.setattr(stage_mod, "REGISTRY_ERRORS", [])
    yield
    stage_mod._REGISTRY.clear()
    stage_mod._REGISTRY.update(saved)
    Echo.type_name = ""


def test_entry_point_stages_are_registered(fresh_registry: None) -> None:
    reg = stage_mod.registry()
    assert reg["thirdparty.echo"] is Echo
    assert "util.passthrough" in reg and "source.synthetic" in reg
    assert len(stage_mod.REGISTRY_ERRORS) == 1 and "thirdparty.broken" in stage_mod.REGISTRY_ERRORS[0]


def test_stages_json_lists_ports_types_params(
    fresh_registry: None, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["stages", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    echo = out["stages"]["thirdparty.echo"]
    assert echo["inputs"]["x"]["schema"] == "mlrecon.Scalar"
    assert echo["outputs"]["y"]["schema"] == "mlrecon.Scalar"
    assert echo["params"]["gain"] == {
        "type": "float",
        "required": False,
        "default": 1.0,
        "doc": "multiplier",
        "min": 0.0,
        "max": None,
        "choices": None,
        "path": False,
    }
    syn = out["stages"]["source.synthetic"]
    assert syn["source"] is True and syn["outputs"]["color"]["schema"] == "foxglove.RawImage"
    assert out["stages"]["sink.mcap"]["params"]["path"]["required"] is True
    assert out["errors"] and "thirdparty.broken" in out["errors"][0]


def test_stages_text_and_unknown_type(fresh_registry: None, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["stages", "util.slow"]) == 0
    text = capsys.readouterr().out
    assert "util.slow" in text and "delay_s" in text and "drop-oldest" in text
    assert main(["stages", "util.pasthrough"]) == 2
    assert "did you mean util.passthrough" in capsys.readouterr().err
