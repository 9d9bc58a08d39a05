"""segment.reference mask quality against /truth/probe_mask: precision, recall, IoU; grow_px 0 as baseline.

On simulated scans (phantom A, ``seeds`` per scan mode, default 3, from ``first_seed`` 100, ``seconds``
default 6, 640x480), the default segmenter is run at its 3 Hz cadence on the recorded colour and depth,
and each mask is scored against the simulator's mask of the visible probe. The baseline in the same run
is the same segmenter without the growth into the probe's depth holes (``grow_px`` 0, the segmenter before
the ninth session). Where the mask misses probe pixels, the report splits them by why: the colour model
said background (``missed_colour``), the pixel has no depth (``missed_no_depth``), or neither (the height
test, the opening, or the component choice: ``missed_other``); each a fraction of the probe's pixels.

Options: ``seeds``, ``first_seed``, ``seconds``, ``resolution``, ``phantoms`` (default ``A``; e.g.
``A,B,C``: phantom B's dark side faces are a probe-coloured surface beside the probe), ``recordings=DIR``
(use ``DIR/<mode>_<seed>.mcap`` on phantom A, as ``mlrecon bench track`` keeps them, and
``DIR/<phantom>_<mode>_<seed>.mcap`` on the others, where it exists), ``keep=DIR``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.cli.bench import BENCH_DIR, load_path
from mlrecon.errors import OptionError

_pipeline = load_path(BENCH_DIR / "_pipeline.py")
MODES = ("linear", "back-and-forth", "spiral")
PHANTOMS = ("A", "B", "C")


def scan_name(phantom: str, mode: str, seed: int) -> str:
    """``MODE_SEED`` on phantom A (the name ``mlrecon bench track`` keeps), else ``PHANTOM_MODE_SEED``."""
    return f"{mode}_{seed}" if phantom == "A" else f"{phantom}_{mode}_{seed}"


def _recording(opts: dict[str, Any], workdir: Path, mode: str, seed: int, phantom: str = "A") -> Path:
    seconds = float(opts.get("seconds", 6))
    resolution = str(opts.get("resolution", "640x480"))
    name = scan_name(phantom, mode, seed)
    given = _pipeline.given_recording(opts, name, mode=mode, seed=seed, seconds=seconds, phantom=phantom)
    if given is not None:
        return given
    out = workdir / f"{name}.mcap"
    _pipeline.run_mlrecon(*_pipeline.simulate_args(mode, seed, seconds, resolution, out, phantom=phantom))
    return out


def score_masks(rec: Path, grow_px: int, downsample: int = 2, cadence_s: float = 1 / 3) -> dict[str, float]:
    """Mean mask scores of segment.reference (default mesh references) on one recording.

    Returns
    -------
    dict
        ``precision``, ``recall``, ``iou`` (means over the checks where the probe is visible),
        ``recall_min`` (the worst check), ``missed_colour`` / ``missed_no_depth`` / ``missed_other``
        (means, fractions of the probe's pixels), ``checks``.
    """
    from mlrecon.io.mcap_io import read
    from mlrecon.render.mesh import make_linear_probe
    from mlrecon.stages.segment import render_references, segment_params_for
    from mlrecon.track.appearance import ReferenceAppearance

    mesh = make_linear_probe()
    params = segment_params_for(mesh, grow_px=grow_px)
    model = ReferenceAppearance(render_references(mesh, 2), params)
    topics = ["/camera/color", "/camera/depth", "/camera/calibration", "/truth/probe_mask"]
    frames: dict[str, dict[int, np.ndarray]] = {t: {} for t in topics[:2] + topics[3:]}
    K: np.ndarray | None = None
    last = -(10**18)
    rows = []
    s = downsample
    for topic, t, p in read(rec, topics):
        if topic == "/camera/calibration":
            K = np.asarray(p.K, float).copy()
            K[:2] /= s
            continue
        frames[topic][t] = p.data
        if K is None or not all(t in f for f in frames.values()):
            continue
        c, d, truth = (frames[k].pop(t) for k in ("/camera/color", "/camera/depth", "/truth/probe_mask"))
        for f in frames.values():  # frames of other times never complete now
            for k in [k for k in f if k < t]:
                del f[k]
        if (t - last) * 1e-9 < cadence_s - 1e-3:
            continue
        last = t
        c, d, truth = c[::s, ::s], d[::s, ::s], truth[::s, ::s] > 0
        m = model.segment(c, d, K)
        n = int(truth.sum())
        if n == 0:
            continue
        colour = model.probability(c) > params.threshold
        no_depth = ~((d >= params.d_min) & (d <= params.d_max))
        miss = truth & ~m
        rows.append(
            (
                (m & truth).sum() / max(int(m.sum()), 1),
                (m & truth).sum() / n,
                (m & truth).sum() / max(int((m | truth).sum()), 1),
                (miss & ~colour).sum() / n,
                (miss & colour & no_depth).sum() / n,
                (miss & colour & ~no_depth).sum() / n,
            )
        )
    a = np.array(rows, float).reshape(-1, 6)
    keys = ("precision", "recall", "iou", "missed_colour", "missed_no_depth", "missed_other")
    out = {k: float(a[:, i].mean()) if len(a) else float("nan") for i, k in enumerate(keys)}
    out["recall_min"] = float(a[:, 1].min()) if len(a) else float("nan")
    out["checks"] = len(a)
    return out


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick"))
    seeds = int(options.get("seeds", 1 if quick else 3))
    first = int(options.get("first_seed", 100))
    if quick:
        options = {**options, "seconds": options.get("seconds", 2)}
    from mlrecon.track.appearance import SegmentParams

    phantoms = [p.strip() for p in str(options.get("phantoms", "A")).split(",") if p.strip()]
    unknown = [p for p in phantoms if p not in PHANTOMS]
    if unknown or not phantoms:
        raise OptionError(
            f"option phantoms: expected a comma-separated list of {', '.join(PHANTOMS)}, got "
            f"{options.get('phantoms')!r}"
        )
    keep = options.get("keep")
    t0 = time.perf_counter()
    scans = []
    with tempfile.TemporaryDirectory(prefix="bench_segment_") as tmp:
        workdir = Path(str(keep)) if keep and keep not in ("1", "true") else Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        for phantom in phantoms:
            for mode in MODES:
                for seed in range(first, first + seeds):
                    rec = _recording(options, workdir, mode, seed, phantom)
                    ours = score_masks(rec, grow_px=SegmentParams.grow_px)
                    base = score_masks(rec, grow_px=0)
                    scans.append(
                        {"scan": scan_name(phantom, mode, seed), "ours": ours, "baseline_grow_px_0": base}
                    )
    mean = {
        side: {
            k: float(np.nanmean([s[side][k] for s in scans]))
            for k in ("precision", "recall", "iou", "recall_min")
        }
        for side in ("ours", "baseline_grow_px_0")
    }
    return {
        "scans": scans,
        "mean": mean,
        "recall_ratio": mean["ours"]["recall"] / max(mean["baseline_grow_px_0"]["recall"], 1e-9),
        "bench_wall_s": time.perf_counter() - t0,
    }
