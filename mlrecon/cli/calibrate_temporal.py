"""``mlrecon calibrate temporal``: lag between a B-mode stream and a pose stream.

``--fixed`` is the video (a PLUS sequence or an MCAP recording with an image channel), ``--moving`` the
poses (a PLUS tracker sequence or an MCAP recording with a Pose channel). ``lag_s`` follows PLUS's
``TrackerLagSec`` sign; ``us_lag_s`` is MLRecon's (how late the US stream is logged). See
docs/calibration.md.
"""

from __future__ import annotations

import argparse
import json
import sys

from mlrecon.calib import calibration_file
from mlrecon.calib.temporal import PLUS_DEFAULT_MAX_LAG_S, lag_from_poses
from mlrecon.calib.temporal_io import fixed_signal, moving_positions
from mlrecon.errors import UserError
from mlrecon.io.plus_config import read_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--fixed", required=True, metavar="SEQ|REC.mcap", help="B-mode video of a moving flat reflector"
    )
    p.add_argument(
        "--moving", required=True, metavar="SEQ|REC.mcap", help="probe poses during the same motion"
    )
    p.add_argument(
        "--fixed-channel", default="/us/image", help="image channel of an MCAP --fixed (default /us/image)"
    )
    p.add_argument(
        "--moving-channel",
        default=None,
        help="Pose channel of an MCAP --moving (default: /tracker/probe_to_reference, /probe/pose/refined or "
        "/probe/pose/tracked, the first present)",
    )
    p.add_argument(
        "--moving-transform",
        default="ProbeToReference",
        help="transform of a PLUS --moving sequence (default ProbeToReference, composed through the tracker)",
    )
    p.add_argument(
        "--clip", nargs=4, type=int, metavar=("X", "Y", "W", "H"), help="line-search rectangle, pixels"
    )
    p.add_argument(
        "--plus-config",
        metavar="XML",
        help="take the line-search rectangle (ClipRectangleOrigin/Size) and MaximumMovingLagSec from this "
        "config's <vtkPlusTemporalCalibrationAlgo> (or older <vtkTemporalCalibrationAlgo>) element",
    )
    p.add_argument(
        "--max-lag",
        type=float,
        default=None,
        help="largest |lag| searched, seconds (default 2; 0.5, PLUS's tool default, with --plus-compatible)",
    )
    p.add_argument(
        "--resolution", type=float, default=0.001, help="fine search step, seconds (default 0.001)"
    )
    p.add_argument(
        "--plus-compatible",
        action="store_true",
        help="PLUS's exact definition (common time range shrunk by the max lag, clamped ends, smallest-|lag| "
        "sign); only for short max lags (see docs/calibration.md)",
    )
    p.add_argument("--out", metavar="FILE.yaml", help="write the lag as an MLRecon calibration YAML")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


TEMPORAL_ELEMENTS = ("vtkPlusTemporalCalibrationAlgo", "vtkTemporalCalibrationAlgo")


def _ints(text: str, what: str, path: str) -> tuple[int, int]:
    try:
        a, b = (int(float(v)) for v in text.split())
    except ValueError as e:
        raise UserError(f"{path}: {what} {text!r} is not two numbers") from e
    return a, b


def plus_temporal_settings(path: str) -> tuple[tuple[int, int, int, int] | None, float | None]:
    """Clip rectangle and MaximumMovingLagSec of a PLUS config's temporal calibration element.

    PLUS's ``vtkPlusTemporalCalibrationAlgo::ReadConfiguration`` reads them from its own element (named
    ``vtkTemporalCalibrationAlgo`` in older configs), not from ``<Segmentation>`` (the N-wire wire
    segmentation's rectangle). Without them the whole frame is searched, as PLUS does.
    """
    cfg = read_config(path)
    for tag in TEMPORAL_ELEMENTS:
        attrs = cfg.element_attributes(tag)
        if not attrs:
            continue
        clip = None
        if "ClipRectangleOrigin" in attrs and "ClipRectangleSize" in attrs:
            x, y = _ints(attrs["ClipRectangleOrigin"], f"<{tag}> ClipRectangleOrigin", path)
            w, h = _ints(attrs["ClipRectangleSize"], f"<{tag}> ClipRectangleSize", path)
            clip = (x, y, w, h) if w > 0 and h > 0 else None
        lag = None
        if "MaximumMovingLagSec" in attrs:
            try:
                lag = float(attrs["MaximumMovingLagSec"])
            except ValueError as e:
                raise UserError(f"{path}: <{tag}> MaximumMovingLagSec is not a number") from e
        return clip, lag
    return None, None


def _clip(args: argparse.Namespace) -> tuple[tuple[int, int, int, int] | None, float | None]:
    clip, lag = plus_temporal_settings(args.plus_config) if args.plus_config else (None, None)
    if args.clip:
        x, y, w, h = args.clip
        if w <= 0 or h <= 0:
            raise UserError(f"--clip {args.clip}: width and height must be positive")
        clip = (x, y, w, h)
    return clip, lag


def run(args: argparse.Namespace) -> int:
    if not 1e-5 <= args.resolution <= 0.1:
        raise UserError(f"--resolution {args.resolution}: expected 0.00001 to 0.1 seconds")
    clip, config_lag = _clip(args)
    max_lag = args.max_lag if args.max_lag is not None else config_lag
    if max_lag is None:
        max_lag = PLUS_DEFAULT_MAX_LAG_S if args.plus_compatible else 2.0
    if not 0 < max_lag <= 60:
        raise UserError(f"--max-lag {max_lag}: expected a positive number of seconds up to 60")
    if sys.stderr.isatty() and not args.json:
        print("detecting the line in the fixed frames ...", file=sys.stderr)
    ft, fv, nfixed = fixed_signal(args.fixed, args.fixed_channel, clip)
    if len(ft) < 4:
        raise UserError(f"{args.fixed}: a line was found in only {len(ft)} of {nfixed} frames")
    mt, pos, source = moving_positions(args.moving, args.moving_channel, args.moving_transform)
    r = lag_from_poses(ft, fv, mt, pos, max_lag, args.resolution, args.plus_compatible)
    result = {
        "lag_s": r.lag_s,
        "us_lag_s": -r.lag_s,
        "correlation": r.correlation,
        "rms_error": r.rms_error,
        "moving_inverted": r.inverted,
        "plus_compatible": args.plus_compatible,
        "frames_compared": r.frames_compared,
        "fixed_frames": nfixed,
        "fixed_frames_with_line": int(len(ft)),
        "moving_samples": int(len(mt)),
        "moving_source": source,
        "clip": list(clip) if clip else None,
        "max_lag_s": max_lag,
        "resolution_s": args.resolution,
    }
    if args.out:
        result["out"] = str(
            calibration_file.save_yaml(args.out, us_lag_s=-r.lag_s, extra={"lag_correlation": r.correlation})
        )
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"lag_s (PLUS TrackerLagSec) = {r.lag_s:+.4f} s; US stream lag behind poses = {-r.lag_s:+.4f} s "
        f"(correlation {r.correlation:.3f}, line found in {len(ft)}/{nfixed} frames)"
    )
    return 0
