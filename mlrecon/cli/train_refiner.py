"""``mlrecon train-refiner``: train the Pose Refiner on simulated scans and export it to ONNX.

With the defaults it reproduces the shipped ``mlrecon/models/pose_refiner.onnx`` (same seed, same torch build,
single-threaded deterministic kernels). Needs the ``train`` extra (torch, onnx); inference never does.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from mlrecon.errors import UserError

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "models" / "pose_refiner.onnx"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from mlrecon.refine.train import TrainConfig

    d = TrainConfig()
    p.add_argument(
        "--seed", type=int, default=d.seed, help=f"seed of data, init and batch order (default {d.seed})"
    )
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"epochs (default {d.epochs})")
    p.add_argument(
        "--scans", type=int, default=d.n_scans, help=f"simulated training scans (default {d.n_scans})"
    )
    p.add_argument(
        "--window", type=int, default=d.window, help=f"training window, frames (default {d.window})"
    )
    p.add_argument("--batch", type=int, default=d.batch, help=f"batch size (default {d.batch})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"AdamW learning rate (default {d.lr})")
    p.add_argument(
        "--noise-model",
        choices=("hand", "fitted"),
        default=d.noise_model,
        help="error model of the training inputs: hand-set, or fitted to our tracker "
        f"(mlrecon/models/tracker_error_fit.json) (default {d.noise_model})",
    )
    p.add_argument(
        "--spike-rate",
        type=float,
        default=d.spike_rate_hz,
        help=f"spikes per second in the training inputs (default {d.spike_rate_hz}; "
        f"-1: {d.spike_boost:g} times the noise model's own rate)",
    )
    p.add_argument(
        "--channels", type=int, default=d.channels1, help=f"feature channels (default {d.channels1})"
    )
    p.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help="ONNX file to write (a .json goes beside it)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError as e:
        raise UserError(
            "train-refiner needs torch: install the 'train' extra (pip install mlrecon[train])"
        ) from e
    from mlrecon.refine.train import TrainConfig, export_onnx, train, write_metadata

    for name in ("epochs", "scans", "window", "batch", "channels"):
        if getattr(args, name) < 1:
            raise UserError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    if not args.lr > 0:
        raise UserError(f"--lr must be positive, got {args.lr}")
    if not (args.spike_rate >= 0 or args.spike_rate == -1):
        raise UserError(f"--spike-rate must be zero or positive (or -1), got {args.spike_rate}")
    out: Path = args.out
    if out.suffix != ".onnx":
        raise UserError(f"--out {out}: expected a file name ending in .onnx")
    if not out.parent.is_dir():
        raise UserError(f"--out {out}: folder {out.parent} does not exist")
    cfg = TrainConfig(
        seed=args.seed,
        epochs=args.epochs,
        n_scans=args.scans,
        window=args.window,
        batch=args.batch,
        lr=args.lr,
        noise_model=args.noise_model,
        spike_rate_hz=None if args.spike_rate == -1 else args.spike_rate,
        channels1=args.channels,
        channels2=args.channels,
    )
    model_err = cfg.error_model()
    model, history = train(
        cfg, log=lambda m: print(f"train-refiner: {m}", file=sys.stderr, flush=True), error_model=model_err
    )
    export_onnx(model, out)
    meta = out.with_suffix(".json")
    write_metadata(meta, cfg, history, model_err)
    result = {
        "onnx": str(out),
        "metadata": str(meta),
        "config": dataclasses.asdict(cfg),
        "final_loss": history["loss"][-1],
        "seconds": history["seconds"],
        "frames": history["frames"],
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {out} and {meta} (final loss {result['final_loss']:.5f}, {result['seconds']:.0f} s)")
    return 0
