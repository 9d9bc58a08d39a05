"""Shared by the tracking benches: a graph file holding a chosen part of the default ``pipeline.yaml``, so the
benches run exactly the stages (types, wiring, params) that ``mlrecon run`` runs."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from mlrecon.errors import OptionError

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PIPELINE = REPO / "pipeline.yaml"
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


def recording_mismatch(rec: Path, **expected: object) -> str:
    """How the simulated recording ``rec`` differs from the scan a bench asks for ("" if it matches), from
    its ``scene`` metadata: each keyword (``mode``, ``seed``, ``seconds``, ``resolution``, ``phantom``,
    ``faults``, ...) against the recorded value. Numbers compare as numbers (``6`` matches ``6.0``); a
    recording without the metadata differs."""
    from mlrecon.io.mcap_io import read_metadata

    scene = read_metadata(rec).get("scene")
    if scene is None:
        return f"{rec} has no 'scene' metadata (not made by mlrecon simulate)"
    diffs = []
    for key, want in expected.items():
        got = scene.get(key)
        same = got is not None and str(got) == str(want)
        if not same and got is not None and isinstance(want, (int, float)):
            try:
                same = abs(float(got) - float(want)) < 1e-9
            except ValueError:
                same = False
        if not same:
            diffs.append(f"{key}={got} (wanted {want})")
    return f"{rec} was simulated with {', '.join(diffs)}" if diffs else ""


def set_args(overrides: str) -> list[str]:
    """``--set`` arguments for ``mlrecon run`` from ``STAGE.PARAM=VALUE`` settings separated by ``;``."""
    return [a for o in overrides.split(";") if o.strip() for a in ("--set", o.strip())]


def run_mlrecon(*args: str) -> str:
    """Run ``python -m mlrecon ARGS`` in the repository with this interpreter; its stdout, or a
    RuntimeError with the end of its stderr."""
    r = subprocess.run([sys.executable, "-m", "mlrecon", *args], cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"mlrecon {' '.join(args)} failed: {r.stderr.strip()[-2000:]}")
    return r.stdout


def given_recording(opts: dict[str, Any], name: str, **expected: object) -> Path | None:
    """The recording ``NAME.mcap`` in the ``recordings`` folder of a bench's options ``opts`` (None without
    the option or the file), checked to be the scan the bench asks for (``expected``: mode, seed,
    seconds, ...): a recording of another scan is an OptionError that says what differs, never silently
    scored as this one."""
    if not opts.get("recordings"):
        return None
    rec = Path(str(opts["recordings"])) / f"{name}.mcap"
    if not rec.is_file():
        return None
    why = recording_mismatch(rec, **expected)
    if why:
        raise OptionError(f"option recordings: {why}; pass the matching options (e.g. -o seconds=)")
    return rec
