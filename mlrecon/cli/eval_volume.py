"""``mlrecon eval volume``: Dice, Hausdorff (max, 95 %), average surface distance and principal-axis size
errors per structure of a compounded volume against truth labels (protocol in docs/compounding.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mlrecon.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--volume", required=True, help="compounded volume (.nrrd/.mha, camera frame)")
    p.add_argument("--truth", required=True, help="truth label volume (simulator: REC.labels.nrrd)")
    p.add_argument("--coverage", default=None, help="coverage volume (default: VOL.coverage.EXT if present)")
    p.add_argument(
        "--recording",
        default=None,
        help="recording with /truth/phantom_pose (default: the .mcap beside the labels)",
    )
    p.add_argument(
        "--same-frame",
        action="store_true",
        help="labels are already in the volume's frame (no phantom pose needed)",
    )
    p.add_argument(
        "--reference",
        default=None,
        help="volume compounded with true poses: compare segmentations with it instead of the labels",
    )
    p.add_argument(
        "--register",
        action="store_true",
        help="with --reference: register the volume rigidly onto it first (the paper's protocol)",
    )
    p.add_argument("--sigma", type=float, default=2.0, help="smoothing before segmentation, voxels")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def phantom_pose(recording: Path) -> np.ndarray:
    """T_C_Phantom from the first valid /truth/phantom_pose message of ``recording``."""
    from mlrecon.io.mcap_io import read

    if not recording.is_file():
        raise UserError(
            f"{recording}: recording with /truth/phantom_pose not found (give --recording or --same-frame)"
        )
    for _, _, msg in read(recording, ["/truth/phantom_pose"]):
        if getattr(msg, "valid", False):
            return np.asarray(msg.T, float)
    raise UserError(f"{recording}: no valid message on /truth/phantom_pose")


def run(args: argparse.Namespace) -> int:
    from mlrecon.eval.volume import evaluate, resample_labels
    from mlrecon.io.volume_io import coverage_path, read_volume

    vol = read_volume(args.volume)
    labels = read_volume(args.truth)
    if labels.data.dtype != np.uint8 or labels.data.max() > 16:
        raise UserError(
            f"{args.truth}: expected a uint8 label volume (0 background, 1 tissue, 2 lesion, "
            f"3 vessel...), got {labels.data.dtype} with maximum {labels.data.max()}"
        )
    cov_p = Path(args.coverage) if args.coverage else coverage_path(args.volume)
    coverage = read_volume(cov_p).data if cov_p.is_file() else None
    if args.same_frame:
        T = np.eye(4)
    else:
        lp = Path(args.truth)
        rec = Path(args.recording) if args.recording else lp.with_name(lp.name.split(".labels")[0] + ".mcap")
        T = phantom_pose(rec)
    truth = resample_labels(labels, vol, T)
    ref = ref_cov = None
    if args.reference:
        from mlrecon.eval.volume import resample_volume

        rv = read_volume(args.reference)
        rc_p = coverage_path(args.reference)
        rc = read_volume(rc_p) if rc_p.is_file() else None
        T_vol_ref = None
        if args.register:
            from mlrecon.eval.volume import register_rigid

            T_ref_vol = register_rigid(
                vol, rv, moving_coverage=coverage, fixed_coverage=None if rc is None else rc.data
            )
            T_vol_ref = np.linalg.inv(T_ref_vol)
        ref = resample_volume(rv, vol, T_vol_ref)
        ref_cov = resample_volume(rc, vol, T_vol_ref) if rc is not None else None
    metrics = evaluate(
        vol, truth, coverage=coverage, reference=ref, reference_coverage=ref_cov, sigma_vox=args.sigma
    )
    if not metrics:
        raise UserError(
            f"{args.volume}: no truth structure (lesion, vessel) lies inside the reconstructed "
            "region; nothing to evaluate"
        )
    result = {
        "volume": str(args.volume),
        "truth": str(args.truth),
        "structures": [m.as_dict() for m in metrics],
        "dice_min": min(m.dice for m in metrics),
        "asd_max_mm": max(m.asd_mm for m in metrics),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"{'structure':12s} {'dice':>6s} {'HD mm':>7s} {'HD95 mm':>8s} {'ASD mm':>7s}  size error mm (axes)"
    )
    for m in metrics:
        se = " ".join(f"{v:+.2f}" for v in m.size_error_mm)
        print(
            f"{m.name + str(m.component):12s} {m.dice:6.3f} {m.hausdorff_mm:7.2f} {m.hausdorff95_mm:8.2f} "
            f"{m.asd_mm:7.2f}  {se}",
            file=sys.stdout,
        )
    return 0
