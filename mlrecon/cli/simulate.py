"""``mlrecon simulate``: write a simulated RGB-D + ultrasound recording with ground truth."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mlrecon.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scene",
        default="freehand",
        choices=("freehand", "nwire", "water-tank"),
        help="freehand scan of a phantom (default), N-wire calibration phantom, or water-tank bottom",
    )
    p.add_argument(
        "--mode",
        default="linear",
        choices=("linear", "back-and-forth", "spiral", "free"),
        help="scan mode of the freehand scene",
    )
    p.add_argument(
        "--phantom",
        default="A",
        choices=("A", "B", "C"),
        help="A: rectangular, 8 lesions; B: rectangular, 4 vessels; C: breast-shaped, 4 lesions",
    )
    p.add_argument("--seconds", type=float, default=10.0, help="duration, seconds (default 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed: the same seed gives the same bytes")
    p.add_argument("--probe-mesh", metavar="FILE.stl", help="probe STL in mm (default: the generated probe)")
    p.add_argument(
        "--probe-mesh-frame",
        default="auto",
        choices=("auto", "as-is"),
        help="auto: find the transducer face from the shape; as-is: the STL is already in probe "
        "coordinates (face centre at the origin, +z into the tissue)",
    )
    p.add_argument(
        "--faults", default="", metavar="LIST", help="comma-separated faults: occlusion,out-of-view,rapid"
    )
    p.add_argument(
        "--resolution", default="640x480", metavar="WxH", help="camera resolution (default 640x480)"
    )
    p.add_argument("--camera-hz", type=float, default=30.0, help="camera (and tracker) rate, Hz")
    p.add_argument("--us-hz", type=float, default=20.0, help="B-mode frame rate, Hz")
    p.add_argument(
        "--us-lag",
        type=float,
        default=0.03,
        metavar="SECONDS",
        help="ultrasound stream lag behind the camera, seconds (default 0.03)",
    )
    p.add_argument(
        "--phantom-config",
        metavar="XML",
        help="PLUS XML with a PhantomDefinition for --scene nwire (default: fCal 2.0, shipped)",
    )
    p.add_argument(
        "--label-spacing",
        type=float,
        default=0.0005,
        metavar="METRES",
        help="voxel size of the truth label volume, metres (default 0.0005)",
    )
    p.add_argument("--no-labels", action="store_true", help="do not write the truth label volume")
    p.add_argument(
        "--no-calibration-offset",
        action="store_true",
        help="use the nominal image-to-probe geometry as the truth (no seeded 1 mm / 1 deg offset)",
    )
    p.add_argument(
        "--no-calibration",
        action="store_true",
        help="do not write /calibration/* (the calibration in force) into the recording",
    )
    p.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    p.add_argument("--out", required=True, metavar="REC.mcap", help="output recording")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    from mlrecon.sim.recording import SimConfig, parse_resolution, write_recording

    w, h = parse_resolution(args.resolution)
    if args.probe_mesh and not Path(args.probe_mesh).is_file():
        raise UserError(f"--probe-mesh {args.probe_mesh}: no such file")
    if args.phantom_config and not Path(args.phantom_config).is_file():
        raise UserError(f"--phantom-config {args.phantom_config}: no such file")
    faults = tuple(f.strip() for f in args.faults.split(",") if f.strip())
    config = SimConfig(
        scene=args.scene,
        mode=args.mode,
        phantom=args.phantom,
        seconds=float(args.seconds),
        seed=int(args.seed),
        width=w,
        height=h,
        camera_hz=float(args.camera_hz),
        us_hz=float(args.us_hz),
        us_lag_s=float(args.us_lag),
        faults=faults,
        probe_mesh=args.probe_mesh,
        probe_mesh_frame=args.probe_mesh_frame,
        phantom_config=args.phantom_config,
        label_spacing=float(args.label_spacing),
        calibration_offset=not args.no_calibration_offset,
        write_calibration=not args.no_calibration,
    )
    t0 = time.perf_counter()
    last = [0.0]

    def progress(done: float, total: float) -> None:
        now = time.perf_counter()
        if now - last[0] >= 1.0:
            last[0] = now
            print(f"\rsimulate: {done:6.1f} / {total:.1f} s", end="", file=sys.stderr, flush=True)

    result = write_recording(
        config, args.out, compression=args.compression, write_labels=not args.no_labels, progress=progress
    )
    wall = time.perf_counter() - t0
    if last[0]:
        print(file=sys.stderr)
    result["wall_s"] = round(wall, 3)
    result["realtime_ratio"] = round(wall / config.seconds, 4)
    if args.json:
        print(json.dumps(result))
    else:
        n = sum(result["messages"].values())
        print(
            f"wrote {result['out']}: {n} messages, {result['bytes'] / 1e6:.1f} MB in {wall:.1f} s "
            f"({result['realtime_ratio']:.2f} x real time)"
        )
        if "labels" in result:
            print(f"truth labels: {result['labels']}")
    return 0
