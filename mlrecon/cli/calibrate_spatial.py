"""``mlrecon calibrate spatial``: N-wire ImageToProbe calibration (fCal's method, then a refinement).

The phantom (wire end points), its registration (PhantomToReference) and the segmentation parameters come
from the PLUS configuration; the frames and ProbeTo<...>/ReferenceTo<...> transforms from the sequences.
Errors are PLUS's 3D reprojection errors, so they compare with fCal's results file. See docs/calibration.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from mlrecon.calib import calibration_file
from mlrecon.calib.fcal import calibrate_spatial
from mlrecon.calib.recording_input import sequence_from_recording, spacing_from_header
from mlrecon.calib.temporal_io import is_mcap
from mlrecon.calib.wire_segmentation import SegmentationParams
from mlrecon.errors import UserError
from mlrecon.io.plus_config import PlusConfig, read_config, transform_element_text
from mlrecon.io.plus_sequence import PlusSequence, read_sequence


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plus-config", required=True, metavar="XML", help="PLUS configuration with PhantomDefinition"
    )
    p.add_argument(
        "--calibration",
        required=True,
        metavar="SEQ|REC.mcap",
        help="calibration sweep (PLUS sequence or MCAP)",
    )
    p.add_argument(
        "--validation", required=True, metavar="SEQ|REC.mcap", help="validation sweep (PLUS sequence or MCAP)"
    )
    p.add_argument(
        "--image-channel", default="/us/image", help="MCAP input: B-mode channel (default /us/image)"
    )
    p.add_argument(
        "--pose-channel",
        default="/tracker/probe_to_reference",
        help="MCAP input: T_Reference_Probe Pose channel (default /tracker/probe_to_reference)",
    )
    p.add_argument(
        "--lag",
        type=float,
        default=None,
        metavar="SECONDS",
        help="MCAP input: US lag, poses are taken at log time - lag (default: the recording's "
        "/calibration/us_lag, else 0)",
    )
    p.add_argument(
        "--phantom-is-reference",
        action="store_true",
        help="the pose reference frame is the phantom frame (PhantomToReference = identity, e.g. simulator)",
    )
    p.add_argument("--spacing", type=float, metavar="MM_PER_PX", help="override ApproximateSpacingMmPerPixel")
    p.add_argument(
        "--clip", nargs=4, type=int, metavar=("X", "Y", "W", "H"), help="override the clip rectangle"
    )
    p.add_argument(
        "--out",
        metavar="FILE",
        help="write the result: .yaml (MLRecon calibration) or .xml (the PLUS config with the new Transform)",
    )
    p.add_argument(
        "--no-refine",
        action="store_true",
        help="report PLUS's linear least-squares result instead of the 3D wire-distance refinement",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _load(path: str, args: argparse.Namespace) -> PlusSequence:
    if is_mcap(path):
        seq, _lag = sequence_from_recording(path, args.image_channel, args.pose_channel, args.lag)
        return seq
    return read_sequence(path)


def _params(cfg: PlusConfig, seq: PlusSequence, args: argparse.Namespace) -> SegmentationParams:
    params = SegmentationParams.from_config(cfg.segmentation, cfg.name)
    spacing = args.spacing
    if spacing is None and "ApproximateSpacingMmPerPixel" not in cfg.segmentation:
        spacing = spacing_from_header(seq)
    if spacing is not None:
        if not spacing > 0:
            raise UserError(f"--spacing {spacing}: expected a positive number of mm per pixel")
        params = replace(params, spacing_mm_per_px=float(spacing))
    if args.clip:
        x, y, w, h = args.clip
        if w <= 0 or h <= 0:
            raise UserError(f"--clip {args.clip}: width and height must be positive")
        params = replace(params, clip_origin=(x, y), clip_size=(w, h), full_frame=False)
    return params


def run(args: argparse.Namespace) -> int:
    cfg = read_config(args.plus_config)
    cfg.require_phantom()
    cal = _load(args.calibration, args)
    val = _load(args.validation, args)
    params = _params(cfg, cal, args)
    show = sys.stderr.isatty() and not args.json

    def progress(label: str, i: int, n: int) -> None:
        if show and (i % 10 == 0 or i == n - 1):
            print(f"\rsegmenting {label} frames {i + 1}/{n}   ", end="", file=sys.stderr, flush=True)

    result = calibrate_spatial(
        cfg,
        cal,
        val,
        refine=not args.no_refine,
        progress=progress,
        params=params,
        t_reference_phantom=np.eye(4) if args.phantom_is_reference else None,
    )
    if show:
        print(file=sys.stderr)
    t = np.array(result["image_to_probe"])
    err = float(result["pre3d_validation_mean_mm"])  # type: ignore[arg-type]
    result["plus_transform_element"] = transform_element_text(t, "Image", "Probe", err)
    if args.out:
        out = calibration_file.save(
            args.out,
            t,
            err,
            base_config=args.plus_config,
            extra={
                "method": "N-wire, PLUS LSQ + 3D wire-distance refinement"
                if not args.no_refine
                else "PLUS LSQ",
                "pre3d_validation_std_mm": result["pre3d_validation_std_mm"],
                "pre3d_calibration_mean_mm": result["pre3d_calibration_mean_mm"],
                "calibration": str(Path(args.calibration)),
                "validation": str(Path(args.validation)),
                "plus_config": str(Path(args.plus_config)),
                "plus_transform_element": result["plus_transform_element"],
            },
        )
        result["out"] = str(out)
    if args.json:
        print(json.dumps(result))
        return 0
    print("ImageToProbe (pixels -> mm):")
    for row in t:
        print("  " + "  ".join(f"{v:12.6g}" for v in row))
    print(
        f"3D reprojection error (PLUS PRE3D): validation {err:.3f} "
        f"+- {result['pre3d_validation_std_mm']:.3f} mm, "
        f"calibration {result['pre3d_calibration_mean_mm']:.3f} mm "
        f"(linear fit alone: validation {result['pre3d_validation_mean_mm_lsq']:.3f} mm)"
    )
    print(
        f"frames segmented: calibration {result['frames_segmented']}/{result['frames_total']} "
        f"(skipped {result['frames_skipped'] or 'none'}), validation "
        f"{result['validation_frames_segmented']}/{result['validation_frames_total']}"
    )
    if args.out:
        print(f"wrote {result['out']}")
    return 0
