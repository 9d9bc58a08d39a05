"""Nothing recorded is lost: a SIGKILLed ``mlrecon run --output`` is read by ``mlrecon inspect`` and replayed
by ``mlrecon run --input``; every ``on_error`` policy leaves a valid recording and names stage, channel and
log time.

Already covered elsewhere (referenced in docs/reliability.md): SIGINT/SIGTERM -> summary + exit 130/143
(``tests/test_cli_run.py::test_signal_finishes_the_recording``), SIGKILL loses at most ~1 s
(``tests/test_cli_run.py::test_sigkill_loses_at_most_about_a_second``), policies at the scheduler level
(``tests/test_scheduler.py::test_on_error_*``, ``tests/test_scheduler_live.py``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import KillLiveRun
from mcap.reader import make_reader

from mlrecon.cli import main
from mlrecon.io.mcap_io import Recorder, read
from mlrecon.runtime.messages import Scalar

LIVE = """
stages:
  - name: cam
    uses: source.synthetic
    outputs: {color: /camera/color, depth: /camera/depth, value: /v}
    params: {rate_hz: 30, duration_s: 0, width: 32, height: 24}
  - name: copy
    uses: util.passthrough
    inputs: {in: /camera/depth}
    outputs: {out: /depth/copy}
"""
REPLAY = """
stages:
  - name: p
    uses: util.passthrough
    inputs: {in: /camera/color}
    outputs: {out: /replayed}
"""


def write(folder: Path, text: str, name: str = "g.yaml") -> Path:
    p = folder / name
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return p


def cli(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(
        [sys.executable, "-m", "mlrecon", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "Traceback" not in r.stderr, r.stderr
    return r


def test_sigkilled_recording_is_inspected_and_replayed(tmp_path: Path, kill_live_run: KillLiveRun) -> None:
    out = tmp_path / "killed.mcap"
    t_open, t_kill = kill_live_run(write(tmp_path, LIVE), out, tmp_path, 2.5)
    assert not out.read_bytes().endswith(b"\x89MCAP0\r\n")  # really killed: no footer, no closing magic

    r = cli("inspect", out, "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["summary"] is False and info["recovered"] is True
    color = info["channels"]["/camera/color"]
    # at 30 Hz from the start of the run: at most about one second (the open chunk) is lost
    assert color["count"] >= 30 * ((t_kill - t_open) - 1.6), color
    assert color["end_ns"] / 1e9 >= (t_kill - t_open) - 1.6
    assert info["channels"]["/depth/copy"]["count"] >= color["count"] - 31

    replay = tmp_path / "replay.mcap"
    r = cli(
        "run", write(tmp_path, REPLAY, "r.yaml"), "--input", out, "--output", replay, "--json", cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    assert sum("no readable summary" in ln for ln in r.stderr.splitlines()) == 1
    got = [t for tp, t, _p in read(replay) if tp == "/replayed"]
    assert len(got) == color["count"] and got == sorted(got)
    r = cli("inspect", replay, "--json", cwd=tmp_path)
    info2 = json.loads(r.stdout)
    assert info2["summary"] is True  # the replay's own recording is finished properly
    assert info2["channels"]["/camera/color"]["sha256"] == color["sha256"]  # the recovered bytes, unchanged


# --- on_error policies end to end ----------------------------------------------------------------------

FAULT = """
stages:
  - name: boom
    uses: util.fault
    inputs: {{in: /x}}
    outputs: {{count: /c}}
    params: {{every: 4}}
    on_error: {policy}
  - name: p
    uses: util.passthrough
    inputs: {{in: /x}}
    outputs: {{out: /y}}
"""
N = 10
DT = 100_000_000  # 10 Hz


@pytest.fixture(scope="module")
def scalars(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rec = tmp_path_factory.mktemp("policy") / "in.mcap"
    with Recorder(rec) as r:
        for i in range(N):
            r.write("/x", i * DT, Scalar(float(i)))
    return rec


@pytest.mark.parametrize(
    ("policy", "code", "counts"),
    [
        ("stop", 1, [1, 2, 3]),
        ("skip", 0, [1, 2, 3, 5, 6, 7, 9, 10]),
        ("restart", 0, [1, 2, 3, 1, 2, 3, 1, 2]),
    ],
)
def test_on_error_policy_end_to_end(
    tmp_path: Path,
    scalars: Path,
    capsys: pytest.CaptureFixture[str],
    policy: str,
    code: int,
    counts: list[int],
) -> None:
    out = tmp_path / "o.mcap"
    g = write(tmp_path, FAULT.format(policy=policy))
    assert main(["run", str(g), "--input", str(scalars), "--output", str(out)]) == code
    err = capsys.readouterr().err
    t4 = 3 * DT  # the 4th message fails
    named = f"stage 'boom' failed on /x at log time {t4} ns (0.300000 s): RuntimeError: injected fault"
    assert named in err, err
    if policy != "stop":
        assert f"at log time {7 * DT} ns" in err  # the 8th fails too and is reported
        assert f"(on_error: {policy}, error 2)" in err
    assert main(["inspect", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["summary"] is True and info["damage"]["bad_chunks"] == 0
    assert [p.value for tp, _t, p in read(out) if tp == "/c"] == counts
    ys = [p.value for tp, _t, p in read(out) if tp == "/y"]
    # the other stage is unaffected: everything (skip, restart), or what came before the stop
    assert ys == list(np.arange(N, dtype=float)) if policy != "stop" else ys == [0.0, 1.0, 2.0]
    boom = [p for tp, _t, p in read(out) if tp == "/runtime/stats" and p.stage == "boom"]
    assert boom and boom[-1].errors == (1 if policy == "stop" else 2)


def test_on_error_stop_in_live_mode_keeps_a_valid_recording(tmp_path: Path) -> None:
    g = write(
        tmp_path,
        """
        stages:
          - name: cam
            uses: source.synthetic
            outputs: {value: /v}
            params: {rate_hz: 50, duration_s: 0, images: false}
          - name: boom
            uses: util.fault
            inputs: {in: /v}
            outputs: {count: /c}
            params: {every: 10}
        """,
    )
    out = tmp_path / "live.mcap"
    r = cli("run", g, "--live", "--no-input", "--output", out, cwd=tmp_path)
    assert r.returncode == 1
    assert "stage 'boom' failed on /v at log time" in r.stderr and "injected fault on message 10" in r.stderr
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert [p.value for tp, _t, p in read(out) if tp == "/c"] == list(np.arange(1.0, 10.0))
