"""A probe mesh in the wrong units is refused at set-up with one sentence naming the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlrecon.cli import main
from mlrecon.errors import UserError
from mlrecon.render.mesh import check_probe_extent, make_convex_probe, save_stl
from mlrecon.runtime.stage import StageConfigError, StageContext
from mlrecon.track.probe_model import probe_mesh_from_context, probe_mesh_in_P


@pytest.fixture
def metres_stl(tmp_path: Path) -> Path:
    p = tmp_path / "probe_in_metres.stl"
    save_stl(p, make_convex_probe(), scale=1.0)  # coordinates in metres: read as mm, 0.17 mm long
    return p


def test_extent_check_names_the_file_and_the_units(metres_stl: Path) -> None:
    with pytest.raises(UserError, match=r"probe_in_metres\.stl: the probe mesh is 0\.174 mm long.*metres"):
        probe_mesh_in_P(metres_stl)
    check_probe_extent(make_convex_probe(), "ok.stl")  # 174 mm: fine


def test_chain_stage_refuses_it_at_setup(metres_stl: Path) -> None:
    ctx = StageContext("track", np.random.default_rng(0), settings={"probe": {"mesh": str(metres_stl)}})
    with pytest.raises(StageConfigError, match=r"^probe\.mesh: .*probe_in_metres\.stl: the probe mesh is"):
        probe_mesh_from_context(ctx)


def test_simulate_refuses_it_before_writing(
    metres_stl: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rec.mcap"
    rc = main(["simulate", "--probe-mesh", str(metres_stl), "--seconds", "1", "--out", str(out)])
    assert rc == 2 and not out.exists()
    err = capsys.readouterr().err
    assert "probe_in_metres.stl: the probe mesh is 0.174 mm long" in err and "Traceback" not in err
