"""Every validation error class names the right file, line and column."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from mlrecon.runtime.graph import GraphError, Problem
from mlrecon.runtime.messages import Image, Pose, Scalar
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage
from mlrecon.runtime.validate import check, load


class Cam(Stage):
    """Test source."""

    outputs = {"color": OutputPort(Image), "value": OutputPort(Scalar)}
    params = {
        "rate": Param(float, 30.0, "Hz", min=1.0, max=100.0),
        "mode": Param(str, "a", choices=("a", "b")),
    }


class Track(Stage):
    """Test consumer with a feedback port."""

    inputs = {"color": InputPort(Image), "reinit": InputPort(Pose, feedback=True, optional=True)}
    outputs = {"pose": OutputPort(Pose)}
    params = {"model": Param(str, doc="model file", path=True), "iters": Param(int, 3, min=1)}


class Check(Stage):
    """Reads poses, writes poses."""

    inputs = {"pose": InputPort(Pose)}
    outputs = {"pose": OutputPort(Pose)}

    def process(self, port: str, log_time_ns: int, payload: object) -> list[Out]:
        return [Out("pose", log_time_ns, payload)]


REG: dict[str, type[Stage]] = {"test.cam": Cam, "test.track": Track, "test.check": Check}


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "g.yaml"
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return p


def problems(tmp_path: Path, text: str, **kw: object) -> list[Problem]:
    graph, probs = check(write(tmp_path, text), stages=REG, **kw)  # type: ignore[arg-type]
    assert graph is None, "expected problems"
    return probs


def pos(text: str, needle: str, nth: int = 0) -> tuple[int, int]:
    """1-based (line, column) of the ``nth`` occurrence of ``needle`` in the dedented graph text."""
    body = textwrap.dedent(text).lstrip("\n")
    i = -1
    for _ in range(nth + 1):
        i = body.index(needle, i + 1)
    line = body.count("\n", 0, i) + 1
    return line, i - (body.rfind("\n", 0, i) + 1) + 1


def at(probs: list[Problem], where: tuple[int, int], *words: str) -> Problem:
    """The problem at ``where`` = (line, column) whose message contains all ``words``."""
    line, column = where
    for p in probs:
        if p.loc.line == line and p.loc.column == column and all(w in p.message for w in words):
            return p
    raise AssertionError(f"no problem at {line}:{column} with {words}; got:\n" + "\n".join(map(str, probs)))


GOOD = """
seed: 3
probe: {mesh: probe.stl}
stages:
  - name: cam
    uses: test.cam
    outputs: {color: /camera/color}
  - name: track
    uses: test.track
    inputs: {color: /camera/color}
    outputs: {pose: /probe/pose}
    params: {model: models/m.onnx}
"""


def test_good_graph_resolves_paths_and_defaults(tmp_path: Path) -> None:
    g = load(write(tmp_path, GOOD), stages=REG)
    assert [n.name for n in g.nodes] == ["cam", "track"]
    assert g.seed == 3
    assert g.node("track").params == {"model": str((tmp_path / "models/m.onnx").resolve()), "iters": 3}
    assert g.node("cam").params == {"rate": 30.0, "mode": "a"}
    assert g.settings["probe"]["mesh"] == str((tmp_path / "probe.stl").resolve())
    assert g.channel_types["/probe/pose"] is Pose
    assert g.order == [0, 1]


def test_yaml_syntax_error_position(tmp_path: Path) -> None:
    probs = problems(tmp_path, "stages:\n  - name: a\n    uses: [x\n  - name: b\n")
    assert len(probs) == 1 and "YAML syntax error" in probs[0].message
    assert probs[0].loc.file.endswith("g.yaml") and probs[0].loc.line == 4
    assert str(probs[0]).startswith(str(tmp_path / "g.yaml") + ":4:")


def test_unknown_stage_type_suggests_closest(tmp_path: Path) -> None:
    text = GOOD.replace("uses: test.track", "uses: test.trak")
    p = at(
        problems(tmp_path, text),
        pos(text, "test.trak"),
        "unknown stage type 'test.trak'",
        "did you mean test.track",
    )
    assert p.loc.file.endswith("g.yaml")


def test_unknown_param_and_missing_required(tmp_path: Path) -> None:
    text = GOOD.replace("params: {model: models/m.onnx}", "params:\n      itres: 4")
    probs = problems(tmp_path, text)
    at(probs, pos(text, "itres"), "no param 'itres'", "did you mean iters")
    at(probs, pos(text, "itres"), "needs param 'model'")


def test_missing_required_param_without_params_key(tmp_path: Path) -> None:
    text = GOOD.replace("    params: {model: models/m.onnx}\n", "")
    at(problems(tmp_path, text), pos(text, "name: track"), "needs param 'model'")


def test_wrong_type_and_out_of_range(tmp_path: Path) -> None:
    text = GOOD.replace(
        "outputs: {color: /camera/color}\n",
        "outputs: {color: /camera/color}\n    params: {rate: 1000, mode: c}\n",
        1,
    )
    text = text.replace("model: models/m.onnx}", "model: m.onnx, iters: two}")
    probs = problems(tmp_path, text)
    at(probs, pos(text, "1000"), "rate", "at most 100.0")
    at(probs, pos(text, "c}"), "mode", "one of 'a', 'b'")
    at(probs, pos(text, "two"), "iters", "expected int, got str 'two'")
    assert len(probs) == 3


def test_port_fed_by_other_message_type(tmp_path: Path) -> None:
    text = GOOD.replace(
        "inputs: {color: /camera/color}",
        "inputs: {color: /camera/color}\n  - name: chk\n"
        "    uses: test.check\n    inputs: {pose: /camera/color}",
    )
    at(
        problems(tmp_path, text),
        pos(text, "/camera/color", 2),
        "expects Pose (foxglove.PoseInFrame)",
        "carries Image",
        "'cam'",
    )


def test_recording_channel_of_other_type(tmp_path: Path) -> None:
    text = GOOD.replace("  - name: cam\n    uses: test.cam\n    outputs: {color: /camera/color}\n", "")
    probs = problems(tmp_path, text, recording_channels={"/camera/color": "foxglove.PoseInFrame"})
    at(probs, pos(text, "/camera/color"), "expects Image", "carries Pose", "input recording")


def test_input_nothing_writes_and_recording_lacks(tmp_path: Path) -> None:
    text = GOOD.replace("inputs: {color: /camera/color}", "inputs: {color: /camera/colour}")
    at(
        problems(tmp_path, text, recording_channels={"/us/image": "foxglove.RawImage"}),
        pos(text, "/camera/colour"),
        "reads /camera/colour",
        "no stage writes",
        "the input recording lacks it",
    )
    at(
        problems(tmp_path, text, recording_channels={}),
        pos(text, "/camera/colour"),
        "no input recording is given",
    )
    # without a known recording the channel is assumed to come from one
    g, probs = check(write(tmp_path, text), stages=REG)
    assert g is not None and not probs
    # and a recording that has it is fine
    g, probs = check(
        write(tmp_path, text), stages=REG, recording_channels={"/camera/colour": "foxglove.RawImage"}
    )
    assert g is not None and g.from_recording == {"/camera/colour": "foxglove.RawImage"}


def test_two_writers_of_one_channel(tmp_path: Path) -> None:
    text = GOOD + "  - name: cam2\n    uses: test.cam\n    outputs: {color: /camera/color}\n"
    line = pos(text, "outputs: {color")[0]
    at(
        problems(tmp_path, text),
        pos(text, "/camera/color", 2),
        f"/camera/color is written by both 'cam' (line {line}) and 'cam2'",
    )


def test_cycle_and_feedback_edges(tmp_path: Path) -> None:
    loop = """
    stages:
      - name: a
        uses: test.check
        inputs: {pose: /b}
        outputs: {pose: /a}
      - name: b
        uses: test.check
        inputs: {pose: /a}
        outputs: {pose: /b}
    """
    at(problems(tmp_path, loop), pos(loop, "/b"), "cycle between stages a -> b -> a")
    self_loop = (
        "stages:\n  - name: a\n    uses: test.check\n    inputs: {pose: /a}\n    outputs: {pose: /a}\n"
    )
    at(problems(tmp_path, self_loop), pos(self_loop, "/a"), "cycle between stages a -> a")
    # the same loop through a feedback port is fine
    fb = GOOD.replace("inputs: {color: /camera/color}", "inputs: {color: /camera/color, reinit: /reinit}")
    fb += (
        "  - name: chk\n    uses: test.check\n    inputs: {pose: /probe/pose}\n    outputs: {pose: /reinit}\n"
    )
    g = load(write(tmp_path, fb), stages=REG)
    assert [g.nodes[i].name for i in g.order] == ["cam", "track", "chk"]


def test_duplicate_stage_name(tmp_path: Path) -> None:
    text = GOOD + "  - name: cam\n    uses: test.cam\n"
    line, col = pos(text, "name: cam", 1)
    at(
        problems(tmp_path, text),
        (line, col + 6),
        f"duplicate stage name 'cam' (first used at line {pos(text, 'cam')[0]})",
    )


def test_unknown_ports_and_stage_keys(tmp_path: Path) -> None:
    text = GOOD.replace(
        "outputs: {pose: /probe/pose}", "outputs: {poses: /probe/pose}\n    cadense: {color: 3}"
    )
    text = text.replace("inputs: {color: /camera/color}", "inputs: {colr: /camera/color}")
    probs = problems(tmp_path, text)
    at(probs, pos(text, "colr"), "no input port 'colr'", "did you mean color")
    at(probs, pos(text, "poses"), "no output port 'poses'", "did you mean pose")
    at(probs, pos(text, "cadense"), "unknown stage key 'cadense'", "did you mean cadence")
    at(probs, pos(text, "{colr"), "needs input port 'color'")


def test_all_problems_reported_together(tmp_path: Path) -> None:
    text = GOOD.replace("uses: test.cam", "uses: test.cma").replace("model: models/m.onnx", "modl: 1")
    text += "  - name: track\n    uses: q\n"
    probs = problems(tmp_path, text)
    assert len(probs) == 4, probs
    assert [p.loc.line for p in probs] == sorted(p.loc.line for p in probs)


def test_python_tags_are_errors_not_code(tmp_path: Path) -> None:
    text = "stages:\n  - name: a\n    uses: !!python/object/apply:os.system [echo hacked]\n"
    probs = problems(tmp_path, text)
    at(
        probs,
        pos(text, "!!python"),
        "YAML tag 'tag:yaml.org,2002:python/object/apply:os.system' is not allowed",
    )
    text2 = "stages:\n  - !!python/object:mlrecon.runtime.stage.Stage {name: a}\n"
    at(problems(tmp_path, text2), pos(text2, "!!python"), "is not allowed")
    text3 = "seed: !!python/name:os.system\nstages: []\n"
    at(problems(tmp_path, text3), pos(text3, "!!python"), "is not allowed")


def test_duplicate_yaml_keys_and_alias_bomb(tmp_path: Path) -> None:
    at(problems(tmp_path, "stages: []\nseed: 1\nseed: 2\n"), (3, 1), "duplicate key 'seed'")
    bomb = "a: &a [x, x, x, x, x, x, x, x, x, x]\n"
    for i in range(1, 9):
        prev = chr(ord("a") + i - 1)
        cur = chr(ord("a") + i)
        bomb += f"{cur}: &{cur} [{', '.join([f'*{prev}'] * 9)}]\n"
    bomb += "stages: []\n"
    probs = problems(tmp_path, bomb)
    assert any("more than" in p.message for p in probs)


def test_settings_shape(tmp_path: Path) -> None:
    text = "seed: -1\nrecord: [camera]\nprobe: stl\nstages: []\n"
    probs = problems(tmp_path, text)
    at(probs, pos(text, "-1"), "seed must be a non-negative integer")
    at(probs, pos(text, "[camera]"), "record must be 'all' or a list")
    at(probs, pos(text, "stl"), "probe must be a mapping")


def test_graph_error_lists_everything(tmp_path: Path) -> None:
    with pytest.raises(GraphError) as ei:
        load(write(tmp_path, GOOD.replace("test.cam", "nope").replace("iters", "x")), stages=REG)
    assert len(ei.value.problems) >= 1 and "more problems" not in str(ei.value) or len(ei.value.problems) > 1


@pytest.mark.parametrize("text", ["", "[]", "stages: 3", "- a\n- b", "stages:\n  - 3\n  - {name: a}"])
def test_shape_problems_are_problems(tmp_path: Path, text: str) -> None:
    probs = problems(tmp_path, text)
    assert probs and all(p.loc.line >= 1 for p in probs)


def test_uses_never_imports_modules(tmp_path: Path) -> None:
    import sys

    before = set(sys.modules)
    text = "stages:\n  - {name: a, uses: 'json.tool:main'}\n  - {name: b, uses: antigravity}\n"
    probs = problems(tmp_path, text)
    assert [p.message.split(";")[0] for p in probs] == [
        "unknown stage type 'json.tool:main'",
        "unknown stage type 'antigravity'",
    ]
    assert "json.tool" not in set(sys.modules) - before and "antigravity" not in sys.modules
