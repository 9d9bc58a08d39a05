"""Shared test fixtures."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PLUS_DIR = (REPO / ".." / "shared" / "data" / "plus").resolve()


@pytest.fixture(scope="session")
def plus_dir() -> Path:
    """The PLUS toolkit reference data, read in place; tests that need it skip where it is absent."""
    if not PLUS_DIR.is_dir():
        pytest.skip(f"PLUS reference data not found at {PLUS_DIR} (it lives in ../shared/data/plus)")
    return PLUS_DIR


def plus_file(name: str) -> Path:
    p = PLUS_DIR / name
    if not p.is_file():
        pytest.skip(f"PLUS reference file {p} is absent")
    return p


KillLiveRun = Callable[[Path, Path, Path, float], tuple[float, float]]


@pytest.fixture
def kill_live_run() -> KillLiveRun:
    """Start ``mlrecon run GRAPH --live --no-input --output OUT`` in a subprocess and SIGKILL it.

    The returned callable takes ``(graph, out, cwd, seconds)``, waits (up to 30 s) for ``out`` to appear,
    lets the run record for ``seconds`` more, kills it and returns the monotonic times ``(t_open, t_kill)``
    in seconds: when the file was seen and when the kill was sent.
    """

    def run(graph: Path, out: Path, cwd: Path, seconds: float) -> tuple[float, float]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mlrecon", "run", str(graph), "--live", "--no-input"]
            + ["--output", str(out)],
            cwd=cwd,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not out.exists():
                time.sleep(0.02)
            t_open = time.monotonic()
            time.sleep(seconds)
            proc.kill()
            t_kill = time.monotonic()
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
        return t_open, t_kill

    return run


@pytest.fixture(scope="session")
def probe_vm(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """The default probe's view model (300 views), built once per test session."""
    from mlrecon.render.mesh import make_linear_probe
    from mlrecon.track.view_model import cached_view_model

    return cached_view_model(make_linear_probe(), tmp_path_factory.mktemp("cache"), n_views=300)
