"""``mlrecon export-plus REC.mcap --out SEQ``: an MCAP recording as a PLUS sequence file.

A recording imported with ``import-plus`` is written back field for field; any other recording is written
from its image channel and its ``/tracker/<a>_to_<b>`` pose channels (metres -> mm).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mlrecon.errors import UserError
from mlrecon.io.plus_mcap import mcap_to_sequence
from mlrecon.io.plus_sequence import write_sequence


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", metavar="REC.mcap", help="recording to convert")
    p.add_argument(
        "--out", required=True, metavar="SEQ", help="sequence file to write (.igs.mha or .igs.nrrd)"
    )
    p.add_argument(
        "--image-channel", default=None, help="image channel (default: the imported one or /us/image)"
    )
    p.add_argument(
        "--pose",
        action="append",
        default=[],
        metavar="NAME=CHANNEL",
        help="transform to write from a Pose channel, e.g. ProbeToReference=/tracker/probe_to_reference "
        "(repeatable; default: every /tracker/<a>_to_<b> channel)",
    )
    p.add_argument("--uncompressed", action="store_true", help="write the image data without compression")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    rec = Path(args.recording)
    if not rec.is_file():
        raise UserError(f"{rec}: no such recording")
    poses = None
    if args.pose:
        poses = {}
        for item in args.pose:
            name, sep, channel = item.partition("=")
            if not sep or not name or not channel.startswith("/"):
                raise UserError(
                    f"--pose {item!r} is not NAME=/channel (e.g. ProbeToReference=/tracker/probe)"
                )
            poses[name[:-9] if name.endswith("Transform") else name] = channel
    seq = mcap_to_sequence(rec, args.image_channel, poses)
    out = write_sequence(seq, args.out, compress=not args.uncompressed)
    result = {
        "input": str(rec),
        "output": str(out),
        "frames": len(seq),
        "transforms": seq.transform_names(),
        "frame_shape": list(seq.images.shape[1:]),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {out}: {len(seq)} frames, transforms {', '.join(seq.transform_names()) or 'none'}")
    return 0
