"""``mlrecon import-plus SEQ --out REC.mcap``: a PLUS sequence file as an MCAP recording.

See :mod:`mlrecon.io.plus_mcap` for the channels written (images, poses in metres, verbatim frame fields).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mlrecon.calib.calibration_file import load_calibration
from mlrecon.io.plus_mcap import IMAGE_CHANNEL, sequence_to_mcap
from mlrecon.io.plus_sequence import read_sequence


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", metavar="SEQ", help="PLUS sequence file (.igs.mha, .seq.mha, .mha, .igs.nrrd)")
    p.add_argument("--out", required=True, metavar="REC.mcap", help="recording to write")
    p.add_argument(
        "--image-channel", default=IMAGE_CHANNEL, help=f"channel for the frames (default {IMAGE_CHANNEL})"
    )
    p.add_argument(
        "--plus-config",
        metavar="XML",
        help="also write this config's Image->Probe Transform (mm -> m) on /calibration/image_to_probe",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    seq = read_sequence(args.sequence)
    out = Path(args.out)
    show = not args.json and sys.stderr.isatty()

    def progress(i: int, n: int) -> None:
        if show and (i % 50 == 0 or i == n - 1):
            print(f"\rimport-plus: frame {i + 1}/{n}", end="", file=sys.stderr, flush=True)

    calibration = load_calibration(args.plus_config) if args.plus_config else None
    summary = sequence_to_mcap(seq, out, args.image_channel, progress, calibration)
    if show:
        print(file=sys.stderr)
    result = {"input": str(seq.path), "output": str(out), **summary}
    if args.json:
        print(json.dumps(result))
    else:
        chans = ", ".join(f"{c} ({n})" for c, n in summary["channels"].items())  # type: ignore[attr-defined]
        print(f"wrote {out}: {summary['frames']} frames; channels {chans}")
    return 0
