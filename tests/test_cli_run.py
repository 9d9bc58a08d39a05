"""`mlrecon run / validate / graph` end to end, signals on a real process, sink path safety."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import KillLiveRun
from mcap.reader import make_reader
from test_scheduler import digests, make_recording

from mlrecon.cli import main
from mlrecon.cli.run import default_input, default_output
from mlrecon.errors import UserError

REPO = Path(__file__).resolve().parents[1]

PIPE = """
seed: 1
stages:
  - name: p
    uses: util.passthrough
    inputs: {in: /x}
    outputs: {out: /y}
  - name: cam
    uses: source.synthetic
    outputs: {value: /v}
    params: {rate_hz: 10, duration_s: 1, images: false}
"""


def write(tmp_path: Path, text: str, name: str = "g.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return p


def test_run_json_records_and_is_deterministic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=20)
    g = write(tmp_path, PIPE)
    outs = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.mcap"
        assert main(["run", str(g), "--input", str(rec), "--output", str(out), "--json"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["output"] == str(out) and summary["exit_code"] == 0 and summary["mode"] == "replay"
        assert {s["stage"] for s in summary["stats"]} == {"p", "cam"}
        outs.append(digests(out))
    assert outs[0] == outs[1] and {"/x", "/y", "/v", "/img", "/other"} <= set(outs[0])


def test_run_text_output_says_where(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    rec = make_recording(tmp_path / "in.mcap", n=5)
    assert main(["run", str(write(tmp_path, PIPE)), "--input", str(rec)]) == 0
    captured = capsys.readouterr()
    assert "recorded to recordings/in.out.mcap" in captured.out
    assert (tmp_path / "recordings" / "in.out.mcap").is_file()
    assert "p " in captured.err and "messages_in" not in captured.err  # the stats table


def test_defaults(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert default_input(Path("other.yaml")) is None  # the default pipeline would simulate one
    (tmp_path / "recordings").mkdir()
    make_recording(tmp_path / "recordings" / "default.mcap", n=2)
    assert default_input(Path("other.yaml")) == Path("recordings/default.mcap")
    # a graph whose source stage writes every channel it reads runs on its own, default or not
    own_graph = PIPE.replace("inputs: {in: /x}", "inputs: {in: /v}").replace("{out: /y}", "{out: /w}")
    own = write(tmp_path, own_graph)
    assert default_input(own) is None
    assert default_input(write(tmp_path, PIPE, "needs.yaml")) == Path("recordings/default.mcap")  # reads /x
    assert main(["run", str(own), "--output", str(tmp_path / "own.mcap")]) == 0
    assert digests(tmp_path / "own.mcap").keys() == {"/v", "/w"}
    assert default_output(Path("pipeline.yaml"), Path("x/rec.mcap")) == Path("recordings/rec.out.mcap")
    assert default_output(Path("a/pipe.yaml"), None) == Path("out/pipe.mcap")


def test_run_bad_graph_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = write(tmp_path, PIPE.replace("util.passthrough", "util.passthru"))
    assert main(["run", str(bad), "--no-input", "--no-output"]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:4:11: unknown stage type 'util.passthru'" in err and "nothing was run" in err
    assert main(["run", str(bad), "--input", str(tmp_path / "nope.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert main(["run", str(write(tmp_path, PIPE)), "--input", str(tmp_path / "junk.mcap")]) == 2
    assert "junk.mcap: not an MCAP file" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.yaml")]) == 2
    assert "no such pipeline file" in capsys.readouterr().err


def test_run_stage_failure_exit_code(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=10)
    g = write(tmp_path, "stages:\n  - {name: f, uses: util.fault, inputs: {in: /x}, outputs: {count: /c}}\n")
    out = tmp_path / "o.mcap"
    assert main(["run", str(g), "--input", str(rec), "--output", str(out)]) == 1
    assert "stage 'f' failed on /x at log time 66666667 ns" in capsys.readouterr().err
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None  # closed properly
    g2 = write(
        tmp_path, "stages:\n  - {name: f, uses: util.fault, inputs: {in: /x}, params: {fail_setup: true}}\n"
    )
    assert main(["run", str(g2), "--input", str(rec), "--no-output"]) == 2
    assert "stage 'f' (util.fault): stage 'f' was asked to fail its setup" in capsys.readouterr().err


def test_sink_paths_outside_allowed_folders_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    rec = make_recording(tmp_path / "in.mcap", n=4)
    sink = "stages:\n  - {{name: s, uses: sink.mcap, inputs: {{a: /x, b: /img}}, params: {{path: {}}}}}\n"
    outside = tmp_path.parent / f"{tmp_path.name}-elsewhere" / "x.mcap"
    for bad in (str(outside), "../escape.mcap", "out/../../escape.mcap"):
        g = write(tmp_path, sink.format(bad))
        assert main(["run", str(g), "--input", str(rec), "--no-output"]) == 2
        assert "outside the allowed folders" in capsys.readouterr().err
    assert not outside.exists()
    g = write(tmp_path, sink.format("out/sink.mcap"))
    assert main(["run", str(g), "--input", str(rec), "--no-output"]) == 0
    assert f"stage 's' wrote {tmp_path / 'out' / 'sink.mcap'}" in capsys.readouterr().out
    assert set(digests(tmp_path / "out" / "sink.mcap")) == {"/x", "/img"}
    # --allow-write opens another folder
    g = write(tmp_path, sink.format(str(outside)))
    assert (
        main(["run", str(g), "--input", str(rec), "--no-output", "--allow-write", str(outside.parent)]) == 0
    )
    assert outside.is_file()


def test_validate_prints_every_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    g = write(
        tmp_path, PIPE.replace("util.passthrough", "util.passthru").replace("rate_hz: 10", "rate_hz: -1")
    )
    assert main(["validate", str(g)]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith(f"{g}:4:11: unknown stage type") and lines[1].startswith(
        f"{g}:10:23: param 'rate_hz'"
    )
    assert main(["validate", str(g), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and [(p["line"], p["column"]) for p in out["problems"]] == [(4, 11), (10, 23)]
    ok = write(tmp_path, PIPE)
    assert main(["validate", str(ok)]) == 0
    assert "ok, 2 stages; reads from the recording: /x" in capsys.readouterr().out
    rec = make_recording(tmp_path / "in.mcap", n=2)
    assert main(["validate", str(ok), "--input", str(rec), "--set", "p.x=1"]) == 1
    assert "--set p.x=1: stage 'p' (util.passthrough) has no param 'x'" in capsys.readouterr().out


def test_graph_mermaid_and_dot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    g = write(
        tmp_path, PIPE + "  - {name: q, uses: util.passthrough, inputs: {in: /y}, outputs: {out: /z}}\n"
    )
    assert main(["graph", str(g)]) == 0
    mer = capsys.readouterr().out
    assert (
        mer.startswith("flowchart LR") and 'n_recording -->|"/x"| n_p' in mer and 'n_p -->|"/y"| n_q' in mer
    )
    assert main(["graph", str(g), "--format", "dot"]) == 0
    dot = capsys.readouterr().out
    assert dot.startswith("digraph pipeline {") and 'n_p -> n_q [label="/y"];' in dot


LIVE = """
stages:
  - name: cam
    uses: source.synthetic
    outputs: {color: /camera/color, depth: /camera/depth}
    params: {rate_hz: 30, duration_s: 0, width: 32, height: 24}
  - name: slow
    uses: util.slow
    inputs: {in: /camera/color}
    outputs: {out: /slow}
    params: {delay_s: 0.05}
"""


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_finishes_the_recording(tmp_path: Path, sig: int, code: int) -> None:
    g = write(tmp_path, LIVE)
    out = tmp_path / "live.mcap"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlrecon", "run", str(g), "--live", "--no-input", "--output", str(out)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 20_000):
            time.sleep(0.1)
        assert out.exists(), "the run never started recording"
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, stderr.decode()
    assert b"recorded to" in stdout and b"interrupted by signal" in stderr
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count > 10
        topics = {ch.topic for ch in summary.channels.values()}
    assert {"/camera/color", "/camera/depth", "/slow", "/runtime/stats"} <= topics


def test_sigkill_loses_at_most_about_a_second(tmp_path: Path, kill_live_run: KillLiveRun) -> None:
    from mlrecon.io.mcap_io import read_raw

    out = tmp_path / "killed.mcap"
    t_open, t_kill = kill_live_run(write(tmp_path, LIVE), out, tmp_path, 2.0)
    with pytest.warns(Warning, match="no readable summary"):
        last = max(t for topic, _s, t, _d in read_raw(out) if topic == "/camera/color")
    # log time runs with the wall clock from the start of the run (after the file was opened)
    assert last / 1e9 >= (t_kill - t_open) - 1.6


def test_rrd_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=5)
    rrd = tmp_path / "run.rrd"
    assert (
        main(["run", str(write(tmp_path, PIPE)), "--input", str(rec), "--no-output", "--rrd", str(rrd)]) == 0
    )
    assert f"Rerun log in {rrd}" in capsys.readouterr().out
    assert rrd.is_file() and rrd.stat().st_size > 100


def test_unwritable_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = make_recording(tmp_path / "in.mcap", n=2)
    (tmp_path / "adir").mkdir()
    assert (
        main(["run", str(write(tmp_path, PIPE)), "--input", str(rec), "--output", str(tmp_path / "adir")])
        == 2
    )
    err = capsys.readouterr().err
    assert "adir" in err and "cannot" in err and "Traceback" not in err
    assert main(["run", str(write(tmp_path, PIPE)), "--input", str(rec), "--output", str(rec)]) == 2
    assert "is the input recording" in capsys.readouterr().err


def test_truncated_input_replays_what_is_readable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    full = make_recording(tmp_path / "full.mcap", n=250)
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "o.mcap"
    assert main(["run", str(write(tmp_path, PIPE)), "--input", str(cut), "--output", str(out)]) == 0
    err = capsys.readouterr().err
    assert err.count("mlrecon: warning: ") == 1 and "no readable summary" in err and "Traceback" not in err
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None
    from mlrecon.io.mcap_io import read

    ys = sum(1 for topic, _t, _p in read(out) if topic == "/y")
    assert 0 < ys < 250


def test_output_keeps_the_inputs_metadata(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mlrecon.io.mcap_io import Recorder, read, read_metadata

    src = make_recording(tmp_path / "plain.mcap", n=5)
    rec = tmp_path / "in.mcap"
    with Recorder(rec) as w:
        for topic, t, p in read(src):
            w.write(topic, t, p)
        w.add_metadata("scene", {"mode": "linear", "seed": "7"})
    out = tmp_path / "out.mcap"
    assert main(["run", str(write(tmp_path, PIPE)), "--input", str(rec), "--output", str(out)]) == 0
    meta = read_metadata(out)
    assert meta["scene"] == {"mode": "linear", "seed": "7"}
    assert meta["mlrecon.run"]["input"] == str(rec)


def test_the_volume_report_names_each_structure_apart() -> None:
    """Two lesions of one label class are told apart by their component number, as the bench names them."""
    from mlrecon.cli.run_report import format_volume_report

    rows = [
        {"name": "lesion", "component": c, "dice": d, "asd_mm": 0.3, "hausdorff95_mm": 1.0}
        for c, d in ((1, 0.9), (3, 0.8))
    ]
    lines = format_volume_report(rows)
    assert "lesion1 " in lines[1] and "0.90" in lines[1]
    assert "lesion3 " in lines[2] and "0.80" in lines[2]
    assert "no structure" in format_volume_report([])[0]


def test_the_run_report_scores_structures_within_the_sweep_when_the_coverage_is_there(tmp_path: Path) -> None:
    """A lesion the sweep covers half of: scored without a coverage volume (hole filling's extrapolation
    counts as data), not scored with it (under 90 % of it was hit)."""
    import numpy as np

    from mlrecon.cli.run_report import format_volume_report, volume_report
    from mlrecon.io import mcap_io
    from mlrecon.io.volume_io import coverage_path, write_volume
    from mlrecon.runtime.messages import Pose, Volume

    n, s = 40, 0.0005
    z, y, x = np.mgrid[:n, :n, :n]
    lesion = (z - 20) ** 2 + (y - 20) ** 2 + (x - 20) ** 2 <= 36
    labels = np.where(lesion, 2, 1).astype(np.uint8)
    rec = tmp_path / "scan.mcap"
    with mcap_io.Recorder(rec) as r:
        r.write("/truth/phantom_pose", 0, Pose(np.eye(4)))
    write_volume(tmp_path / "scan.labels.nrrd", Volume(labels, np.full(3, s), np.zeros(3)))
    vol = tmp_path / "scan.volume.nrrd"
    half = np.where(z <= 20, 3, 0).astype(np.uint16)  # frames pasted up to the lesion's middle
    values = np.where(lesion, 40, 160).astype(np.uint8)
    write_volume(vol, Volume(values, np.full(3, s), np.zeros(3)), coverage=half)

    whole = volume_report(vol, rec)
    assert whole is not None and len(whole) == 1 and whole[0]["dice"] > 0.8
    assert volume_report(vol, rec, coverage_path(vol)) == []
    assert "no structure" in format_volume_report([], within_sweep=True)[0]
    assert "within the sweep" in format_volume_report(whole, within_sweep=True)[0]
    # a coverage volume of another grid is refused with a sentence naming both files
    write_volume(tmp_path / "other.nrrd", Volume(np.ones((4, 4, 4), np.uint8), np.full(3, s), np.zeros(3)))
    with pytest.raises(UserError, match="does not match"):
        volume_report(vol, rec, tmp_path / "other.nrrd")
