"""Bad sensor data through the default pipeline's stages: each case has a defined, asserted behaviour.

* NaN / zero depth: the probe is not visible to the divergence check (invalid check) and its tracked pose is
  marked missing, never wrong; tracking is re-initialised at the next check on good data.
* inf depth (every other row): treated as no data; tracking goes on, accurate.
* camera intrinsics all zero or all NaN: no pose (marked missing), invalid checks, back on the next good
  frames.
* all-black colour frames: blank frames (``mlrecon.track.frame_check.blank_color``) give an empty mask and
  a missing pose without touching the appearance models; tracking goes on, accurate, on the good frames.
* dropped frames (a 0.5 s pose gap): the compounder skips the B-mode frames across the gap and says how
  many; repeated and non-monotonic timestamps: replay delivers in log-time order, ``inspect`` counts the
  out-of-order messages, refine and compound run through them.
* a stream that stops: the live watchdog warns, and again when it resumes.

The tracking chain is ``bench/track.py``'s ``CHAIN_YAML`` (segment.reference, track.icg, detect.divergence,
reinit.global, as in ``pipeline.yaml``) plus refine.median, with the checks at 10 Hz instead of 3 Hz so
that a short recording (27 frames of the tracker's test scene, 640x480, a 3 cm sweep in 1/3 cm steps
one frame before each check) holds four faults.
"""

from __future__ import annotations

import importlib.util
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mlrecon.cli import main
from mlrecon.geometry.transforms import make_T
from mlrecon.io.mcap_io import Recorder, read
from mlrecon.runtime.messages import Calibration, CameraInfo, Image, Pose, Scalar

REPO = Path(__file__).resolve().parents[1]
N = 27
CHECK_EVERY = 3  # frames between divergence checks at 10 Hz and 30 fps
FRAME_NS = 1e9 / 30


def _chain_yaml() -> str:
    spec = importlib.util.spec_from_file_location("bench_track_for_reliability", REPO / "bench" / "track.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = mod.CHAIN_YAML.replace(
        "    outputs: {mask: /probe/mask}\n", "    outputs: {mask: /probe/mask}\n    cadence: {color: 10}\n"
    ).replace(
        "    outputs: {divergence: /probe/divergence}\n",
        "    outputs: {divergence: /probe/divergence}\n    cadence: {mask: 10}\n",
    )
    assert text.count("cadence: ") == 2
    return text + (
        "  - name: refine\n    uses: refine.median\n    inputs: {pose: /probe/pose/tracked}\n"
        "    outputs: {pose: /probe/pose/refined}\n"
    )


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:  # type: ignore[type-arg]
    """The graph file and N frames of a slow 3 cm sweep in steps: one render per check interval, each frame
    of the interval with its own depth noise (rendered once for every test)."""
    from mlrecon.track.testscene import Frame, TestScene

    d = tmp_path_factory.mktemp("sensor")
    rng = np.random.default_rng(7)
    sc = TestScene()
    steps = [sc.render(T, rng) for T in sc.sweep(N // CHECK_EVERY + 1, rng, length_m=0.03)]
    frames = []
    for i in range(N):
        f = steps[(i + 1) // CHECK_EVERY]  # the probe steps one frame before each check
        v = f.depth > 0
        depth = f.depth.copy()
        depth[v] = np.round((depth[v] + rng.normal(0, 5e-4, int(v.sum()))) * 1000.0) / 1000.0
        frames.append((sc, Frame(f.color, depth, f.mask, f.T_C_P)))
    g = d / "chain.yaml"
    g.write_text(_chain_yaml())
    return g, frames


def doctored(path: Path, frames: list, faults: dict[int, str]) -> Path:  # type: ignore[type-arg]
    """Write the frames with ``faults[i]`` applied to frame i: depth "nan", "zero", "inf" (every other
    row), colour "black", or intrinsics "k-zero" / "k-nan" (K all zeros / all NaN)."""
    with Recorder(path) as r:
        for i, (sc, f) in enumerate(frames):
            t = int(i * FRAME_NS)
            color, depth = f.color.copy(), f.depth.copy()
            kind = faults.get(i)
            if kind == "nan":
                depth[:] = np.nan
            elif kind == "zero":
                depth[:] = 0.0
            elif kind == "inf":
                depth[::2] = np.inf
            elif kind == "black":
                color[:] = 0
            K = {"k-zero": np.zeros((3, 3)), "k-nan": np.full((3, 3), np.nan)}.get(kind or "", sc.K)
            r.write("/camera/calibration", t, CameraInfo(K, sc.width, sc.height))
            r.write("/camera/color", t, Image(color, "rgb8", "camera"))
            r.write("/camera/depth", t, Image(depth.astype(np.float32), "32FC1", "camera"))
            r.write("/truth/probe_pose", t, Pose(f.T_C_P))
    return path


def run_chain(graph: Path, rec: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, list]:  # type: ignore[type-arg]
    out = rec.with_suffix(".out.mcap")
    assert main(["run", str(graph), "--input", str(rec), "--output", str(out)]) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
    chans: dict[str, list] = {}  # type: ignore[type-arg]
    for topic, t, p in read(out):
        chans.setdefault(topic, []).append((round(t / FRAME_NS), p))
    for topic, t, p in read(rec, ["/truth/probe_pose"]):
        chans.setdefault(topic, []).append((round(t / FRAME_NS), p))
    return chans


def errors_mm(chans: dict[str, list], channel: str) -> dict[int, float | None]:  # type: ignore[type-arg]
    """Frame -> position error of a valid pose (mm), None for a missing pose; one message per frame."""
    truth = dict(chans["/truth/probe_pose"])
    poses = chans[channel]
    assert [i for i, _p in poses] == list(range(N)), f"{channel}: not one pose per frame"
    out: dict[int, float | None] = {}
    for i, p in poses:
        if p.valid:
            assert np.isfinite(p.T).all(), (channel, i)
            out[i] = float(np.linalg.norm(p.T[:3, 3] - truth[i].T[:3, 3]) * 1000)
        else:
            out[i] = None
    return out


DEPTH_FAULTS = {**dict.fromkeys(range(3, 6), "nan"), **dict.fromkeys(range(15, 18), "zero")}
DEPTH_FAULTS.update(dict.fromkeys(range(21, 24), "inf"))


def test_nan_zero_inf_depth(
    scene: tuple[Path, list], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # type: ignore[type-arg]
    graph, frames = scene
    chans = run_chain(graph, doctored(tmp_path / "depth.mcap", frames, DEPTH_FAULTS), capsys)
    err = errors_mm(chans, "/probe/pose/tracked")
    wrong = {i: e for i, e in err.items() if e is not None and e > 5.0}
    assert not wrong, f"valid poses more than 5 mm off: {wrong}"
    # NaN and zero depth: the pose is missing, not wrong
    assert all(err[i] is None for i in (3, 4, 5, 15, 16, 17)), err
    # ... and the checks on those frames say the probe is not visible (invalid), not "diverged"
    checks = dict(chans["/probe/divergence"])
    for i in (3, 15):
        assert not checks[i].valid and "not visible" in checks[i].reason, (i, checks[i])
        assert np.isfinite(checks[i].threshold_m)
    # re-initialised at the first check on good depth, and accurate
    for good in (range(0, 3), range(6, 15), range(18, 21), range(24, N)):
        assert all(err[i] is not None for i in good), (list(good), err)
    # inf on every other row: treated as no data, tracking goes on
    assert sum(err[i] is not None for i in range(21, 24)) >= 2, err
    # the refiner keeps missing poses missing and never invents a non-finite one (errors_mm checks);
    # a centred median lags the 1.1 mm/frame sweep by up to half its window at the segment ends
    ref = errors_mm(chans, "/probe/pose/refined")
    assert all(ref[i] is None for i in (3, 4, 5, 15, 16, 17))
    assert all(e is None or e < 8.0 for e in ref.values()), {i: e and round(e, 2) for i, e in ref.items()}


def test_zero_and_nan_intrinsics(
    scene: tuple[Path, list],  # type: ignore[type-arg]
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    graph, frames = scene
    faults = {**dict.fromkeys(range(9, 12), "k-zero"), **dict.fromkeys(range(15, 18), "k-nan")}
    chans = run_chain(graph, doctored(tmp_path / "k.mcap", frames, faults), capsys)
    err = errors_mm(chans, "/probe/pose/tracked")
    wrong = {i: e for i, e in err.items() if e is not None and e > 5.0}
    assert not wrong, f"valid poses more than 5 mm off: {wrong}"
    assert all(err[i] is None for i in faults), err  # no camera model: no pose, marked missing
    checks = dict(chans["/probe/divergence"])
    assert not checks[9].valid and not checks[15].valid
    assert all(err[i] is not None for i in (*range(0, 9), *range(12, 15), *range(18, N))), err


def test_all_black_colour_frames(
    scene: tuple[Path, list], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # type: ignore[type-arg]
    graph, frames = scene
    chans = run_chain(
        graph, doctored(tmp_path / "black.mcap", frames, dict.fromkeys(range(9, 12), "black")), capsys
    )
    err = errors_mm(chans, "/probe/pose/tracked")
    wrong = {i: e for i, e in err.items() if e is not None and e > 5.0}
    assert not wrong, f"valid poses more than 5 mm off: {wrong}"
    assert all(err[i] is not None for i in range(15, N)), err  # tracking again within two checks


# --- timestamps, gaps, a stream that stops ----------------------------------------------------------------

MS = 1_000_000
COMPOUND = """
stages:
  - name: refine
    uses: refine.median
    inputs: {pose: /probe/pose/tracked}
    outputs: {pose: /probe/pose/refined}
  - name: compound
    uses: compound.volume
    inputs: {image: /us/image, pose: /probe/pose/refined, calibration: /calibration/image_to_probe}
    outputs: {volume: /volume}
    params: {hole_filling: none}
"""


def _posed_recording(path: Path) -> Path:
    """30 Hz poses along z with a 0.5 s gap (frames 20..34 dropped), frame 10 repeated, frames 40 and 41
    written in swapped order; 20 Hz B-mode frames; one calibration."""
    with Recorder(path) as rec:
        rec.write("/calibration/image_to_probe", 0, Calibration(np.diag([2e-4, 2e-4, 1.0, 1.0]), 0.0))
        order = [i for i in range(60) if not 20 <= i < 35]
        k = order.index(40)
        order[k], order[k + 1] = order[k + 1], order[k]
        for i in order:
            t = int(i * 1000 / 30) * MS
            pose = Pose(make_T(np.eye(3), np.array([0.0, 0.0, 0.0005 * i])))
            rec.write("/probe/pose/tracked", t, pose)
            if i == 10:
                rec.write("/probe/pose/tracked", t, pose)
        for t in range(50, 2000, 50):
            rec.write("/us/image", t * MS, Image(np.full((30, 40), 100, np.uint8), "mono8"))
    return path


def test_gaps_repeated_and_non_monotonic_timestamps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = _posed_recording(tmp_path / "posed.mcap")
    assert main(["inspect", str(rec), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["out_of_order"] == {"/probe/pose/tracked": 1}  # frame 40 written after 41
    g = tmp_path / "g.yaml"
    g.write_text(textwrap.dedent(COMPOUND).lstrip())
    out = tmp_path / "o.mcap"
    assert main(["run", str(g), "--input", str(rec), "--output", str(out)]) == 0
    err = capsys.readouterr().err
    # US frames at 0.65 .. 1.15 s lie in the pose gap: skipped and counted (11), the other 28 compounded
    assert "compound: 11 frames skipped (0 without a pose, 11 across a pose gap" in err, err
    assert "), 28 compounded" in err, err
    refined = [t for tp, t, _p in read(out) if tp == "/probe/pose/refined"]
    assert len(refined) == 46 and refined == sorted(refined)  # replayed in log-time order, repeat kept
    vols = [p for tp, _t, p in read(out) if tp == "/volume"]
    assert len(vols) == 1 and vols[0].data.max() == 100
    assert main(["inspect", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["out_of_order"] == {}


def test_a_stream_that_stops_is_reported_live(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--realtime`` (live semantics on a recording): 0.3 s of messages, 2.5 s of nothing, 0.3 s more."""
    rec = tmp_path / "stall.mcap"
    with Recorder(rec) as r:
        for t in [*range(0, 300, 50), *range(2800, 3100, 50)]:
            r.write("/x", t * MS, Scalar(float(t)))
    g = tmp_path / "g.yaml"
    g.write_text("stages:\n  - {name: p, uses: util.passthrough, inputs: {in: /x}, outputs: {out: /y}}\n")
    out = tmp_path / "o.mcap"
    assert main(["run", str(g), "--input", str(rec), "--output", str(out), "--realtime"]) == 0
    err = capsys.readouterr().err
    assert "warning: the input recording has delivered nothing for 2.0 s (stream stopped?)" in err, err
    assert "warning: the input recording resumed after 2." in err, err
    assert sum(1 for tp, _t, _p in read(out) if tp == "/y") == 12
