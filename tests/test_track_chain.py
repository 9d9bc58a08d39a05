"""The whole tracking chain (segment.reference -> track.icg -> detect.divergence -> reinit.global, with the
feedback edges) through the real runtime on a short synthetic recording with an occlusion: first pose from
the global search, accuracy of /probe/pose/tracked, the occlusion detected, missing poses, recovery."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlrecon.cli import main
from mlrecon.eval.poses import PoseSeries, pose_metrics
from mlrecon.io.mcap_io import Recorder, read
from mlrecon.runtime.messages import CameraInfo, Image, Pose
from mlrecon.track.testscene import TestScene

CHAIN = Path(__file__).resolve().parents[1] / "bench" / "track.py"
N, OCC = 40, (14, 22)  # frames; the occluder covers the probe in frames [14, 22)


@pytest.fixture(scope="module")
def chain_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("chain")
    rng = np.random.default_rng(7)
    sc = TestScene()
    rec = d / "rec.mcap"
    with Recorder(rec) as r:
        for i, T in enumerate(sc.sweep(N, rng, length_m=0.1)):
            t = int(i * 1e9 / 30)
            f = sc.render(T, rng, occluder=OCC[0] <= i < OCC[1])
            r.write("/camera/calibration", t, CameraInfo(sc.K, sc.width, sc.height))
            r.write("/camera/color", t, Image(f.color, "rgb8", "camera"))
            r.write("/camera/depth", t, Image(f.depth, "32FC1", "camera"))
            r.write("/truth/probe_pose", t, Pose(f.T_C_P))
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_track", CHAIN)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    yaml = d / "chain.yaml"
    yaml.write_text(mod.CHAIN_YAML)
    out = d / "out.mcap"
    assert main(["run", str(yaml), "--input", str(rec), "--output", str(out)]) == 0
    return rec, out


def _series(path: Path, channel: str) -> PoseSeries:
    return PoseSeries.from_samples((t, p.T, p.valid) for _c, t, p in read(path, [channel]))


def test_chain_tracks_and_recovers(chain_run: tuple[Path, Path]) -> None:
    rec, out = chain_run
    est, truth = _series(out, "/probe/pose/tracked"), _series(rec, "/truth/probe_pose")
    assert len(est) == N  # one tracked pose per frame, every one released
    assert np.array_equal(est.t_ns, truth.t_ns)
    # first pose from the global search at the first check
    assert est.valid[0]
    m = pose_metrics(est, truth)
    assert m["APE_mm"] < 2.0 and m["ARE_deg"] < 2.0, m
    # during the occlusion the poses are missing, not wrong
    assert not est.valid[OCC[0] + 2 : OCC[1]].any()
    # back within 1 s (30 frames) of the probe being visible again, and accurate
    back = OCC[1] + int(np.argmax(est.valid[OCC[1] :]))
    assert est.valid[OCC[1] :].any() and back - OCC[1] <= 30
    e = np.linalg.norm(est.T[back:, :3, 3] - truth.T[back:, :3, 3], axis=1)
    assert np.all(e[est.valid[back:]] < 0.005)


def test_chain_checks(chain_run: tuple[Path, Path]) -> None:
    _, out = chain_run
    checks = [(t, c) for _ch, t, c in read(out, ["/probe/divergence"])]
    assert len(checks) >= 4  # ~3 Hz over 1.3 s
    gaps = np.diff([t for t, _ in checks])
    assert np.all(gaps >= 0.3e9)  # the segmenter's cadence
    assert checks[0][1].diverged and checks[0][1].reason == "tracker has no pose"
    t_occ = (OCC[0] * 1e9 / 30, OCC[1] * 1e9 / 30)
    # during the occlusion: the probe is invisible (invalid check) or the tracker lost (diverged)
    during = [c for t, c in checks if t_occ[0] <= t < t_occ[1]]
    assert during and all((not c.valid) or c.diverged for c in during)
    # consistent checks outside the occlusion have the two centroids close together
    ok = [c for t, c in checks if c.valid and not c.diverged]
    assert ok and all(c.distance_m < 0.03 < c.threshold_m for c in ok)


def test_bench_chain_with_the_trusted_prior_wired(tmp_path: Path) -> None:
    # bench track -o prior=1: the tracker's raw poses also feed reinit.global's optional pose port, and the
    # graph still validates (no new cycle: raw comes from the tracker, reinit's output is the feedback edge)
    import importlib.util

    import yaml

    spec = importlib.util.spec_from_file_location("bench_track", CHAIN)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.chain_yaml(False) == mod.CHAIN_YAML
    graph = yaml.safe_load(mod.chain_yaml(True))
    reinit = next(s for s in graph["stages"] if s["uses"] == "reinit.global")
    assert reinit["inputs"]["pose"] == "/probe/pose/raw"
    path = tmp_path / "chain.yaml"
    path.write_text(mod.chain_yaml(True))
    assert main(["validate", str(path)]) == 0
