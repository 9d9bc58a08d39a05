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
from mlrecon.calib.temporal import estimate_lag
from mlrecon.calib.temporal_io import fixed_signal, moving_signal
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
        help="take the line-search rectangle from this config's <Segmentation>",
    )
    p.add_argument("--max-lag", type=float, default=2.0, help="largest |lag| searched, seconds (default 2)")
    p.add_argument("--resolution", type=float, default=0.001, help="resampling step, seconds (default 0.001)")
    p.add_argument("--out", metavar="FILE.yaml", help="write the lag as an MLRecon calibration YAML")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _clip(args: argparse.Namespace) -> tuple[int, int, int, int] | None:
    if args.clip:
        x, y, w, h = args.clip
        if w <= 0 or h <= 0:
            raise UserError(f"--clip {args.clip}: width and height must be positive")
        return (x, y, w, h)
    if args.plus_config:
        seg = read_config(args.plus_config).segmentation
        o, s = seg.get("ClipRectangleOrigin"), seg.get("ClipRectangleSize")
        try:
            x, y = (int(v) for v in o)  # type: ignore[attr-defined]
            w, h = (int(v) for v in s)  # type: ignore[attr-defined]
        except (TypeError, ValueError) as e:
            raise UserError(
                f"{args.plus_config}: <Segmentation> has no two-number ClipRectangleOrigin/Size"
            ) from e
        return (x, y, w, h)
    return None


def run(args: argparse.Namespace) -> int:
    if not 0 < args.max_lag <= 60:
        raise UserError(f"--max-lag {args.max_lag}: expected a positive number of seconds up to 60")
    if not 1e-5 <= args.resolution <= 0.1:
        raise UserError(f"--resolution {args.resolution}: expected 0.00001 to 0.1 seconds")
    clip = _clip(args)
    if sys.stderr.isatty() and not args.json:
        print("detecting the line in the fixed frames ...", file=sys.stderr)
    ft, fv, nfixed = fixed_signal(args.fixed, args.fixed_channel, clip)
    if len(ft) < 4:
        raise UserError(f"{args.fixed}: a line was found in only {len(ft)} of {nfixed} frames")
    window = (float(ft.min()) - args.max_lag, float(ft.max()) + args.max_lag)
    mt, mv, source = moving_signal(args.moving, args.moving_channel, args.moving_transform, window)
    r = estimate_lag(ft, fv, mt, mv, args.max_lag, args.resolution)
    result = {
        "lag_s": r.lag_s,
        "us_lag_s": -r.lag_s,
        "correlation": r.correlation,
        "moving_inverted": r.inverted,
        "fixed_frames": nfixed,
        "fixed_frames_with_line": int(len(ft)),
        "moving_samples": int(len(mt)),
        "moving_source": source,
        "clip": list(clip) if clip else None,
        "max_lag_s": args.max_lag,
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
