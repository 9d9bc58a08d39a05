"""What ``mlrecon run`` says after a run: where the outputs are, how to look at them, and, on a simulated
recording, the pose and reconstruction metrics against its ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mlrecon.errors import UserError

DEFAULT_RECORDING = Path("recordings") / "default.mcap"
# The bundled default: a 10 s back-and-forth scan of phantom A (lesions), seed 0, at the Astra 2's resolution.
DEFAULT_SIM_ARGS: dict[str, Any] = {
    "mode": "back-and-forth",
    "phantom": "A",
    "seconds": 10.0,
    "seed": 0,
    "resolution": "640x480",
}


def ensure_default_recording() -> Path:
    """``recordings/default.mcap``, simulated on first use (about a minute on two cores)."""
    if DEFAULT_RECORDING.is_file():
        return DEFAULT_RECORDING
    import argparse
    import sys

    from mlrecon.cli import simulate

    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    argv = ["--out", str(DEFAULT_RECORDING)]
    for key, value in DEFAULT_SIM_ARGS.items():
        argv += [f"--{key}", str(value)]
    print(
        f"mlrecon: no recording given; simulating the default recording {DEFAULT_RECORDING} "
        f"({', '.join(f'{k} {v}' for k, v in DEFAULT_SIM_ARGS.items())}) once",
        file=sys.stderr,
    )
    DEFAULT_RECORDING.parent.mkdir(parents=True, exist_ok=True)
    partial = DEFAULT_RECORDING.with_suffix(".partial.mcap")
    argv[1] = str(partial)
    try:
        code = simulate.run(parser.parse_args(argv))
        if code:
            raise UserError(f"simulating the default recording failed (exit {code})")
        partial.replace(DEFAULT_RECORDING)
        labels = partial.with_name(partial.name.removesuffix(".mcap") + ".labels.nrrd")
        if labels.is_file():
            from mlrecon.eval.volume import labels_path_for

            labels.replace(labels_path_for(DEFAULT_RECORDING))
    finally:
        partial.unlink(missing_ok=True)
    return DEFAULT_RECORDING


def pose_report(output: Path, input_path: Path) -> dict[str, dict[str, Any]]:
    """Pose metrics of the tracked and refined channels of ``output`` against ``/truth/probe_pose`` of
    ``input_path``; empty where there is no truth."""
    from mlrecon.cli.eval_poses import load_pose_series
    from mlrecon.eval.poses import pose_metrics

    try:
        truth = load_pose_series(input_path, "/truth/probe_pose")
    except UserError:
        return {}
    report: dict[str, dict[str, Any]] = {}
    for channel in ("/probe/pose/tracked", "/probe/pose/refined"):
        try:
            est = load_pose_series(output, channel)
        except UserError:
            continue
        report[channel] = dict(pose_metrics(est, truth))
    return report


def volume_report(
    volume_file: Path, input_path: Path, coverage_file: Path | None = None
) -> list[dict[str, Any]] | None:
    """Reconstruction metrics of a written volume against a simulated recording's truth labels; with
    ``coverage_file`` (the volume's hit counts) each structure is scored within the sweep only, so that a
    lesion the probe passed over half is not counted as half missed."""
    from mlrecon.eval.volume import evaluate_simulated
    from mlrecon.io.volume_io import read_volume

    volume = read_volume(volume_file)
    coverage = None
    if coverage_file is not None:
        coverage = read_volume(coverage_file).data
        if coverage.shape != volume.data.shape:
            raise UserError(
                f"{coverage_file}: coverage grid {coverage.shape} does not match the volume's "
                f"{volume.data.shape} ({volume_file})"
            )
    metrics = evaluate_simulated(volume, input_path, coverage)
    return None if metrics is None else [m.as_dict() for m in metrics]


def format_pose_report(report: dict[str, dict[str, Any]]) -> list[str]:
    keys = ("APE_mm", "ARE_deg", "MD_mm", "MRE_deg", "FDR_pct", "TD_mm", "missing_pct")
    lines = []
    for channel, m in report.items():
        parts = [f"{k} {m[k]:.2f}" for k in keys if isinstance(m.get(k), (int, float))]
        lines.append(f"mlrecon: {channel} vs /truth/probe_pose: {', '.join(parts)}")
    return lines


def format_volume_report(rows: list[dict[str, Any]], within_sweep: bool = False) -> list[str]:
    if not rows:
        return ["mlrecon: volume vs truth labels: no structure was covered well enough to score"]
    where = ", within the sweep" if within_sweep else ""
    lines = [f"mlrecon: volume vs truth labels (per structure{where}):"]
    for r in rows:
        name = f"{r['name']}{r['component']}"  # lesion1, lesion3: the bench's names for them
        lines.append(
            f"mlrecon:   {name:<10s} Dice {r['dice']:.2f}  ASD {r['asd_mm']:.2f} mm  "
            f"HD95 {r['hausdorff95_mm']:.2f} mm"
        )
    return lines
