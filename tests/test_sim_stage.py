"""The source.sim stage and the N-wire phantom definition."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlrecon.errors import UserError
from mlrecon.runtime.stage import StageConfigError, StageContext, registry
from mlrecon.sim.nwire import load_phantom_definition, wire_intersections
from mlrecon.sim.recording import SimConfig, Simulation


def make_stage(**params: object):  # type: ignore[no-untyped-def]
    cls = registry()["source.sim"]
    full = {k: p.default for k, p in cls.params.items()}
    full.update(params)
    return cls(full, StageContext("sim", np.random.default_rng(0)))


def test_stage_matches_simulation() -> None:
    st = make_stage(seconds=0.3, resolution="96x72", seed=4, phantom="C")
    st.setup()
    got = list(st.generate())
    sim = Simulation(SimConfig(seconds=0.3, width=96, height=72, seed=4, phantom="C"))
    want = list(sim.messages())
    assert len(got) == len(want)
    from mlrecon.stages.source_sim import PORT_CHANNEL

    for g, (channel, t, payload) in zip(got, want, strict=True):
        assert PORT_CHANNEL[g.port] == channel and g.log_time_ns == t
        if hasattr(payload, "data"):
            assert np.array_equal(g.payload.data, payload.data)
    times = [g.log_time_ns for g in got]
    assert times == sorted(times)


def test_stage_bad_params() -> None:
    st = make_stage(resolution="huge")
    with pytest.raises(StageConfigError, match="resolution"):
        st.setup()
    st = make_stage(faults=["smoke"])
    with pytest.raises(StageConfigError, match="fault"):
        st.setup()
    st = make_stage(probe_mesh="/nonexistent/probe.stl")
    with pytest.raises(StageConfigError, match="no such STL"):
        st.setup()


def test_stage_probe_mesh_setting(tmp_path: Path) -> None:
    from mlrecon.render.mesh import make_linear_probe, save_stl

    stl = tmp_path / "probe.stl"
    save_stl(stl, make_linear_probe(face_width=0.04))
    cls = registry()["source.sim"]
    full = {k: p.default for k, p in cls.params.items()}
    full.update(seconds=0.2, resolution="64x48")
    st = cls(
        full,
        StageContext(
            "sim", np.random.default_rng(0), settings={"probe": {"mesh": "probe.stl"}}, base_dir=tmp_path
        ),
    )
    st.setup()
    assert st.sim.probe.mesh_source == str(stl)


def test_shipped_definition_matches_plus(plus_dir: Path) -> None:
    ours = load_phantom_definition()
    plus = load_phantom_definition(plus_dir / "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml")
    assert len(ours.patterns) == 3 and all(len(p) == 3 for p in ours.patterns)
    for a, b in zip(ours.wires, plus.wires, strict=True):
        assert a.name == b.name
        assert np.allclose(a.front, b.front) and np.allclose(a.back, b.back)
    assert np.allclose(ours.wires[0].front, [0.030, 0.0, 0.020])  # mm -> m


def test_definition_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.xml"
    bad.write_text("<PlusConfiguration><PhantomDefinition/></PlusConfiguration>")
    with pytest.raises(UserError, match="no Pattern"):
        load_phantom_definition(bad)
    bad.write_text(
        "<PhantomDefinition><Geometry><Pattern Type='NWire'><Wire Name='a' EndPointFront='1 2' "
        "EndPointBack='1 2 3'/></Pattern></Geometry></PhantomDefinition>"
    )
    with pytest.raises(UserError, match="three numbers"):
        load_phantom_definition(bad)
    bad.write_text("not xml <")
    with pytest.raises(UserError, match="not valid XML"):
        load_phantom_definition(bad)


def test_wire_intersections_on_plane() -> None:
    ph = load_phantom_definition()
    # Image plane = the phantom's y = 20 mm plane, pixels of 0.1 mm: u along x, v along -z from z = 30 mm.
    T = np.eye(4)
    T[:3, 0] = (1e-4, 0, 0)
    T[:3, 1] = (0, 0, -1e-4)
    T[:3, 2] = (0, -1e-4, 0)
    T[:3, 3] = (0.0, 0.02, 0.03)
    uv = wire_intersections(T, ph.wires)
    # Wire 7 runs at x = 30 mm, z = 20 mm: u = 300, v = 100. Wire 8 goes from x 55 to 35 over y 0-40: x = 45.
    assert np.allclose(uv[0], [300, 100]) and np.allclose(uv[1], [450, 100])


def test_mlrecon_run_on_simulated_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from mlrecon.cli import main
    from mlrecon.io.mcap_io import read

    g = tmp_path / "sim.yaml"
    g.write_text(
        "stages:\n"
        "  - name: sim\n"
        "    uses: source.sim\n"
        "    outputs: {color: /camera/color, depth: /camera/depth, us_image: /us/image,\n"
        "              truth_probe_pose: /truth/probe_pose}\n"
        "    params: {seconds: 0.5, resolution: 96x72, seed: 2}\n"
    )
    out = tmp_path / "out.mcap"
    # no --no-input: the source stage feeds the graph, so a recordings/default.mcap (the quickstart's) is not
    # replayed
    assert main(["run", str(g), "--output", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["exit_code"] == 0
    topics = {t for t, _, _ in read(out)}
    assert {"/camera/color", "/camera/depth", "/us/image", "/truth/probe_pose"} <= topics
    assert "/truth/labels" not in topics  # unwired ports are not emitted
