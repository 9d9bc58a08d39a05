"""``mlrecon calibrate spatial``: N-wire ImageToProbe calibration (fCal's method, then a refinement).

The phantom (wire end points), its registration (PhantomToReference) and the segmentation parameters come
from the PLUS configuration; the frames and ProbeTo<...>/ReferenceTo<...> transforms from the sequences.
Errors are PLUS's 3D reprojection errors, so they compare with fCal's results file. See docs/calibration.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mlrecon.calib import calibration_file
from mlrecon.calib.fcal import calibrate_spatial
from mlrecon.io.plus_config import read_config, transform_element_text
from mlrecon.io.plus_sequence import read_sequence


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plus-config", required=True, metavar="XML", help="PLUS configuration with PhantomDefinition"
    )
    p.add_argument(
        "--calibration", required=True, metavar="SEQ", help="calibration sweep (PLUS sequence file)"
    )
    p.add_argument("--validation", required=True, metavar="SEQ", help="validation sweep (PLUS sequence file)")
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


def run(args: argparse.Namespace) -> int:
    cfg = read_config(args.plus_config)
    cfg.require_phantom()
    cal = read_sequence(args.calibration)
    val = read_sequence(args.validation)
    show = sys.stderr.isatty() and not args.json

    def progress(label: str, i: int, n: int) -> None:
        if show and (i % 10 == 0 or i == n - 1):
            print(f"\rsegmenting {label} frames {i + 1}/{n}   ", end="", file=sys.stderr, flush=True)

    result = calibrate_spatial(cfg, cal, val, refine=not args.no_refine, progress=progress)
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
