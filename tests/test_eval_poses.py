"""Pose metrics against hand-computed cases, and the ``mlrecon eval poses`` command end to end."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mlrecon.cli import eval_poses
from mlrecon.errors import UserError
from mlrecon.eval.poses import PoseSeries, interpolate_truth, pose_metrics, summarize
from mlrecon.geometry.transforms import make_T, so3_exp
from mlrecon.io.mcap_io import Recorder
from mlrecon.runtime.messages import Pose


def _line_truth(n: int = 101, length_m: float = 0.1, dur_s: float = 1.0) -> PoseSeries:
    t = (np.linspace(0, dur_s, n) * 1e9).astype(np.int64)
    T = np.stack([make_T(np.eye(3), [length_m * i / (n - 1), 0.0, 0.3]) for i in range(n)])
    return PoseSeries(t, T, np.ones(n, bool))


def test_constant_offset_gives_hand_computed_metrics() -> None:
    truth = _line_truth()
    est_T = truth.T.copy()
    est_T[:, 1, 3] += 0.002  # 2 mm off in y
    est_T[:, :3, :3] = so3_exp(np.array([0.0, 0.0, np.radians(1.0)]))
    m = pose_metrics(PoseSeries(truth.t_ns, est_T, truth.valid.copy()), truth)
    assert m["APE_mm"] == pytest.approx(2.0, abs=1e-9)
    assert m["MD_mm"] == pytest.approx(2.0, abs=1e-9)
    assert m["ARE_deg"] == pytest.approx(1.0, abs=1e-9)
    assert m["MRE_deg"] == pytest.approx(1.0, abs=1e-9)
    assert m["TD_mm"] == pytest.approx(100.0, abs=1e-9)
    assert m["FDR_pct"] == pytest.approx(2.0, abs=1e-9)
    # ADR: mean over samples with travelled >= 1 mm of 2 mm / (i mm) ... i = 1..100
    assert m["ADR_pct"] == pytest.approx(100 * np.mean(2.0 / np.arange(1, 101)), rel=1e-9)


def test_growing_drift_and_max() -> None:
    truth = _line_truth()
    est_T = truth.T.copy()
    est_T[:, 2, 3] += np.linspace(0, 0.005, len(truth))  # drift grows to 5 mm
    m = pose_metrics(PoseSeries(truth.t_ns, est_T, truth.valid.copy()), truth)
    assert m["MD_mm"] == pytest.approx(5.0)
    assert m["APE_mm"] == pytest.approx(2.5)
    assert m["FDR_pct"] == pytest.approx(5.0)
    # drift proportional to travel: every ratio is 5 %
    assert m["ADR_pct"] == pytest.approx(5.0)


def test_estimates_between_truth_samples_are_interpolated() -> None:
    truth = _line_truth(n=11)  # samples every 0.1 s, 10 mm apart
    t = np.array([50_000_000, 150_000_000], np.int64)
    Tq, ok = interpolate_truth(truth, t)
    assert ok.all()
    assert Tq[:, 0, 3] == pytest.approx([0.005, 0.015])
    est = PoseSeries(t, Tq.copy(), np.ones(2, bool))
    assert pose_metrics(est, truth)["APE_mm"] == pytest.approx(0.0, abs=1e-12)
    # outside the truth span: not scored
    _, ok2 = interpolate_truth(truth, np.array([-1, 2_000_000_000], np.int64))
    assert not ok2.any()


def test_missing_estimates_are_counted_not_scored() -> None:
    truth = _line_truth()
    v = np.ones(len(truth), bool)
    v[10:30] = False
    est_T = truth.T.copy()
    est_T[10:30, 0, 3] += 1.0  # garbage where missing must not count
    m = pose_metrics(PoseSeries(truth.t_ns, est_T, v), truth)
    assert m["APE_mm"] == pytest.approx(0.0, abs=1e-12)
    assert m["missing_pct"] == pytest.approx(100 * 20 / 101)
    assert m["n_scored"] == 81


def test_align_first_removes_constant_offset() -> None:
    truth = _line_truth()
    off = make_T(so3_exp(np.array([0.0, 0.1, 0.0])), [0.01, 0.0, 0.0])
    est = PoseSeries(truth.t_ns, off @ truth.T, truth.valid.copy())
    assert pose_metrics(est, truth, align="none")["APE_mm"] > 5
    # a constant camera-frame offset (left-multiplied) cancels in T_0^-1 T_i
    m = pose_metrics(est, truth, align="first")
    assert m["APE_mm"] == pytest.approx(0.0, abs=1e-9)
    assert m["ARE_deg"] == pytest.approx(0.0, abs=1e-6)


def test_nothing_scored_gives_nan() -> None:
    truth = _line_truth()
    est = PoseSeries(truth.t_ns, truth.T.copy(), np.zeros(len(truth), bool))
    m = pose_metrics(est, truth)
    assert m["n_scored"] == 0 and math.isnan(float(m["APE_mm"]))


def test_summarize_mean_std() -> None:
    s = summarize([{"APE_mm": 1.0}, {"APE_mm": 3.0}, {"APE_mm": float("nan")}], ["APE_mm"])
    assert (
        s["APE_mm"]["mean"] == 2.0
        and s["APE_mm"]["std"] == pytest.approx(math.sqrt(2))
        and s["APE_mm"]["n"] == 2
    )


def _write_rec(path: Path) -> None:
    truth = _line_truth()
    with Recorder(path) as rec:
        for i, t in enumerate(truth.t_ns):
            rec.write("/truth/probe_pose", int(t), Pose(truth.T[i]))
            T = truth.T[i].copy()
            T[1, 3] += 0.003
            rec.write("/probe/pose/tracked", int(t), Pose(T) if i % 10 else Pose.missing())


def main(argv: list[str]) -> int:
    """Run ``mlrecon eval poses`` as the dispatcher does (UserError -> message on stderr, exit 2)."""
    import sys

    p = argparse.ArgumentParser()
    eval_poses.add_arguments(p)
    try:
        return eval_poses.run(p.parse_args(argv[2:]))
    except UserError as e:
        print(f"mlrecon: {e}", file=sys.stderr)
        return e.exit_code


def test_cli_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "rec.mcap"
    _write_rec(p)
    rc = main(
        [
            "eval",
            "poses",
            "--input",
            str(p),
            "--estimate",
            "/probe/pose/tracked",
            "--truth",
            "/truth/probe_pose",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["APE_mm"] == pytest.approx(3.0, abs=1e-6)  # stored as float64 in protobuf
    assert out["TD_mm"] > 85
    assert out["missing_pct"] == pytest.approx(100 * 11 / 101)
    for k in ("APE_mm", "ARE_deg", "MD_mm", "MRE_deg", "FDR_pct", "ADR_pct", "TD_mm"):
        assert k in out


def test_cli_bad_channel_is_one_sentence(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "rec.mcap"
    _write_rec(p)
    rc = main(["eval", "poses", "--input", str(p), "--estimate", "/nope", "--truth", "/truth/probe_pose"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "/nope" in err and "Traceback" not in err
    rc = main(
        ["eval", "poses", "--input", str(tmp_path / "missing.mcap"), "--estimate", "/a", "--truth", "/b"]
    )
    assert rc == 2
