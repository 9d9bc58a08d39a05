"""``mlrecon eval poses``: accuracy of a pose channel against a ground-truth pose channel.

The metric definitions and the time alignment are documented in :mod:`mlrecon.eval.poses`.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from mlrecon.errors import UserError
from mlrecon.eval.poses import PoseSeries, pose_metrics
from mlrecon.io.mcap_io import read, read_raw
from mlrecon.runtime.messages import Pose

METRIC_KEYS = ("APE_mm", "ARE_deg", "MD_mm", "MRE_deg", "FDR_pct", "ADR_pct", "TD_mm")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--input", required=True, metavar="REC.mcap", help="recording holding both channels")
    p.add_argument(
        "--estimate",
        default="/probe/pose/tracked",
        metavar="CHANNEL",
        help="estimated T_C_P channel (default /probe/pose/tracked)",
    )
    p.add_argument(
        "--truth",
        default="/truth/probe_pose",
        metavar="CHANNEL",
        help="ground-truth T_C_P channel (default /truth/probe_pose)",
    )
    p.add_argument(
        "--truth-input",
        metavar="REC.mcap",
        default=None,
        help="read the truth channel from this recording instead (e.g. the simulated input)",
    )
    p.add_argument(
        "--align",
        choices=("none", "first"),
        default="none",
        help="none: absolute errors in the camera frame; first: relative to the first pose",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def load_pose_series(path: Path, channel: str) -> PoseSeries:
    """Read every :class:`Pose` on ``channel`` of ``path``; UserError if absent or not poses."""
    samples = []
    for _topic, t, payload in read(path, [channel]):
        if not isinstance(payload, Pose):
            raise UserError(f"{path}: channel {channel} carries {type(payload).__name__}, expected Pose")
        samples.append((t, payload.T, payload.valid))
    if not samples:
        topics = sorted({topic for topic, _s, _t, _d in read_raw(path)})
        raise UserError(
            f"{path}: channel {channel} has no messages; channels present: {', '.join(topics) or 'none'}"
        )
    return PoseSeries.from_samples(samples)


def run(args: argparse.Namespace) -> int:
    rec = Path(args.input)
    if not rec.is_file():
        raise UserError(f"{rec}: no such recording (--input)")
    truth_rec = Path(args.truth_input) if args.truth_input else rec
    if not truth_rec.is_file():
        raise UserError(f"{truth_rec}: no such recording (--truth-input)")
    est = load_pose_series(rec, args.estimate)
    truth = load_pose_series(truth_rec, args.truth)
    res = pose_metrics(est, truth, align=args.align)
    if int(res["n_scored"]) == 0:
        raise UserError(
            f"{rec}: no valid sample of {args.estimate} overlaps a valid sample of {args.truth} in time"
        )
    out = {"input": str(rec), "estimate": args.estimate, "truth": args.truth, **res}
    if args.json:
        print(
            json.dumps(
                {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
            )
        )
    else:
        print(
            f"{args.estimate} vs {args.truth} ({res['n_scored']} of {res['n_estimates']} poses scored, "
            f"{float(res['missing_pct']):.1f} % missing, align={args.align})"
        )
        for k in METRIC_KEYS:
            print(f"  {k:8s} {float(res[k]):10.3f}")
    return 0
