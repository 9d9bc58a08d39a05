"""``mlrecon compound``: compound posed B-mode frames into a volume (.mha / .nrrd with a coverage volume).

Input is a PLUS sequence file (with ``--plus-config`` for its calibration and VolumeReconstruction settings,
reconstructed the way PLUS does) or an MCAP recording of our pipeline (/us/image posed by a probe-pose channel
in the camera frame).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from mlrecon.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--input", required=True, help="PLUS sequence (.igs.mha/.seq.nrrd) or recording (.mcap)")
    p.add_argument(
        "--plus-config", help="PLUS configuration XML (CoordinateDefinitions, VolumeReconstruction)"
    )
    p.add_argument("--out", required=True, help="output volume, .mha or .nrrd (coverage beside it)")
    p.add_argument(
        "--backend",
        choices=("auto", "opencl", "numpy"),
        default="auto",
        help="compute backend (auto: OpenCL where it can reproduce the requested arithmetic)",
    )
    p.add_argument(
        "--spacing", type=float, default=None, help="voxel size, mm (default 0.5, or the config's)"
    )
    p.add_argument(
        "--interpolation",
        choices=("nearest", "linear"),
        default=None,
        help="nearest voxel (bin filling) or linear (trilinear splat); overrides the config",
    )
    p.add_argument(
        "--compounding",
        choices=("latest", "mean", "maximum"),
        default=None,
        help="compounding mode; overrides the config",
    )
    p.add_argument(
        "--fill",
        choices=("none", "gradient", "stick", "nearest"),
        default=None,
        help="hole filling for recordings (default gradient); PLUS configs use their HoleFilling",
    )
    p.add_argument(
        "--pose-channel",
        default=None,
        help="pose channel of a recording (default /probe/pose/refined, /probe/pose/tracked, "
        "/truth/probe_pose)",
    )
    p.add_argument("--calibration-channel", default=None, help="calibration channel of a recording")
    p.add_argument(
        "--max-gap",
        type=float,
        default=0.1,
        help="skip frames whose neighbouring poses are more than this apart, s (default 0.1)",
    )
    p.add_argument(
        "--settle",
        type=float,
        default=0.2,
        help="recordings: skip frames this soon after the pose was regained after a missing pose, s "
        "(default 0.2, as the pipeline's compound stage)",
    )
    p.add_argument(
        "--paste-unimaged",
        action="store_true",
        help="recordings: also paste the black pixels below the deepest echo of each column (default: "
        "they carry no signal and are not pasted, as in the pipeline's compound stage)",
    )
    p.add_argument(
        "--max-memory-mb",
        type=float,
        default=4096.0,
        help="refuse volumes whose buffers need more memory, MiB (default 4096)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _backend(requested: str, needs_numpy: bool) -> str:
    if requested == "numpy" or (requested == "auto" and needs_numpy):
        return "numpy"
    try:
        from mlrecon.compound.opencl_backend import device_name

        device_name()
        return "opencl"
    except UserError:
        if requested == "opencl":
            raise
        return "numpy"


def _holes(kind: str) -> list:
    from mlrecon.compound.plus_config import HoleFillingElement

    if kind == "none":
        return []
    if kind == "stick":
        return [HoleFillingElement(type="STICK", stick_length_limit=9, number_of_sticks=1)]
    if kind == "nearest":
        return [HoleFillingElement(type="NEAREST_NEIGHBOR", size=5, min_ratio=0.0)]
    return [HoleFillingElement(type="GRADIENT_AWARE", size=9)]


def run(args: argparse.Namespace) -> int:
    from mlrecon.io.volume_io import coverage_path, write_volume

    inp, out = Path(args.input), Path(args.out)
    if not inp.is_file():
        raise UserError(f"{inp}: input file not found")
    if out.suffix.lower() not in (".mha", ".nrrd"):
        raise UserError(f"--out {out}: the volume file must end in .mha or .nrrd")
    max_bytes = int(args.max_memory_mb * 2**20)
    t0 = time.perf_counter()
    warnings: list[str] = []
    say = (lambda m: None) if args.json else (lambda m: print(m, file=sys.stderr))
    last = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if not args.json and (now - last[0] > 0.5 or done == total):
            last[0] = now
            end = "\n" if done == total else ""
            print(f"\rcompound: {done}/{total} frames", end=end, file=sys.stderr, flush=True)

    if inp.suffix.lower() == ".mcap":
        from mlrecon.compound.reconstruct import Settings
        from mlrecon.compound.recording import read_recording, reconstruct_recording

        if args.plus_config:
            warnings.append("--plus-config ignored for an MCAP recording")
        say(f"compound: reading {inp}")
        rec = read_recording(
            inp, pose_channel=args.pose_channel, calibration_channel=args.calibration_channel
        )
        settings = Settings(
            interpolation=args.interpolation or "nearest",
            compounding=args.compounding or "mean",
            hole_filling=_holes(args.fill or "gradient"),
            skip_unimaged=not args.paste_unimaged,
            max_bytes=max_bytes,
        )
        backend = _backend(args.backend, False)
        say(f"compound: {len(rec.frames)} frames posed by {rec.pose_channel}, backend {backend}")
        res = reconstruct_recording(
            rec,
            settings,
            spacing_m=(args.spacing or 0.5) * 1e-3,
            max_gap_s=args.max_gap,
            settle_s=args.settle,
            backend=backend,
            progress=progress,
        )
        vol, cov = res.volume, res.coverage
        info = {
            "frames_total": res.frames_total,
            "frames_used": res.frames_used,
            "skipped_missing_pose": res.skipped_missing,
            "skipped_pose_gap": res.skipped_gap,
            "pose_channel": res.pose_channel,
            "calibration_channel": res.calibration_channel,
        }
    else:
        from mlrecon.compound.plus_config import read_recon_config
        from mlrecon.compound.plus_input import reconstruct_sequence

        if not args.plus_config:
            raise UserError(
                f"{inp}: a PLUS sequence needs --plus-config (its ImageToProbe calibration and "
                "VolumeReconstruction settings)"
            )
        cfg = read_recon_config(args.plus_config)
        if args.interpolation:
            cfg.interpolation = args.interpolation
        if args.compounding:
            cfg.compounding = args.compounding
        if args.fill is not None:
            cfg.fill_holes = args.fill != "none"
            cfg.hole_filling = _holes(args.fill)
        backend = _backend(args.backend, cfg.compounding == "mean")
        say(f"compound: {inp} with {args.plus_config}, backend {backend}")
        spacing = None if args.spacing is None else np.full(3, args.spacing)
        res2 = reconstruct_sequence(
            inp,
            cfg,
            backend=backend,
            spacing_override_mm=spacing,
            max_bytes=max_bytes,
            allow_fallback=args.backend == "auto",
            progress=progress,
        )
        backend = res2.backend
        vol, cov = res2.volume, res2.coverage
        warnings += res2.warnings
        info = {
            "frames_total": res2.frames_total,
            "frames_used": res2.frames_used,
            "skipped_invalid_transform": res2.frames_skipped,
        }
    write_volume(out, vol, coverage=cov.astype(np.uint16) if cov.max() < 65536 else cov)
    for w in warnings:
        print(f"mlrecon compound: warning: {w}", file=sys.stderr)
    nz, ny, nx = vol.data.shape
    result = {
        "output": str(out),
        "coverage": str(coverage_path(out)),
        "dims": [nx, ny, nz],
        "spacing_mm": [float(v) * 1e3 for v in vol.spacing],
        "origin_mm": [float(v) * 1e3 for v in vol.origin],
        "frame": vol.frame_id,
        "backend": backend,
        "covered_fraction": float(np.count_nonzero(cov) / cov.size),
        "seconds": round(time.perf_counter() - t0, 3),
        "warnings": warnings,
        **info,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"wrote {out} ({nx}x{ny}x{nz} voxels, {vol.spacing[0] * 1e3:.3g} mm, "
            f"{100 * np.count_nonzero(cov) / cov.size:.1f}% covered) and {coverage_path(out)} "
            f"in {time.perf_counter() - t0:.1f} s"
        )
    return 0
