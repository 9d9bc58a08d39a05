"""Shared by the tracking benches: a graph file holding a chosen part of the default ``pipeline.yaml``, so the
benches run exactly the stages (types, wiring, params) that ``mlrecon run`` runs."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import yaml

DEFAULT_PIPELINE = Path(__file__).resolve().parents[1] / "pipeline.yaml"
TRACKING_STAGES = ("segment", "track", "detect", "reinit")


def pipeline_subset(stage_names: Sequence[str], record: Sequence[str] | None = None) -> str:
    """YAML text of the default pipeline reduced to ``stage_names`` (in the pipeline's order), recording
    only ``record`` if given (else everything). Each stage keeps its source text, comments included."""
    text = DEFAULT_PIPELINE.read_text()
    root = yaml.compose(text, Loader=yaml.SafeLoader)
    assert isinstance(root, yaml.MappingNode)
    settings = {k.value: v for k, v in root.value}
    seq = settings["stages"]
    assert isinstance(seq, yaml.SequenceNode)
    blocks: dict[str, str] = {}
    for item in seq.value:
        name = next(v.value for k, v in item.value if k.value == "name")
        blocks[name] = text[item.start_mark.index : item.end_mark.index].rstrip()
    missing = [n for n in stage_names if n not in blocks]
    if missing:
        raise ValueError(f"{DEFAULT_PIPELINE} has no stage named {', '.join(missing)}")
    seed = settings["seed"].value if "seed" in settings else "0"
    recorded = json.dumps(list(record)) if record is not None else "all"
    lines = [f"seed: {seed}", f"record: {recorded}", "stages:"]
    lines += [f"  - {blocks[n]}" for n in blocks if n in stage_names]
    return "\n".join(lines) + "\n"


def simulate_args(
    mode: str, seed: int, seconds: float, resolution: str, out: Path, faults: str = "", phantom: str = "A"
) -> list[str]:
    """``mlrecon simulate`` arguments of a tracking-bench scan (no label volume: the benches score poses)."""
    args = ["simulate", "--mode", mode, "--phantom", phantom, "--seconds", str(seconds), "--seed", str(seed)]
    args += ["--resolution", resolution, "--no-labels", "--out", str(out)]
    return args + (["--faults", faults] if faults else [])
