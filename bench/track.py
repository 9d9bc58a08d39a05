"""Markerless tracking chain: speed of track.icg and segment.reference, first pose, accuracy, recovery.

Options (``-o KEY=VALUE``):

* ``mode=speed`` (default): one simulated 640x480 linear scan (``seconds``, default 10; 4 with --quick);
  median and p99 per-frame wall time of ``track.icg`` and ``segment.reference`` called directly, the wall
  time of the first global search, and the stream time from the first frame to the first valid tracked
  pose. Baseline in the same run: the global search (tracking by detection) per frame, so the ratio says
  how much the frame-to-frame tracker saves; and the 30 Hz frame budget.
* ``mode=accuracy``: the whole chain (segment -> track -> detect -> reinit, through ``mlrecon run``) on
  ``seeds`` (default 5) simulated scans per scan mode (linear, back-and-forth, spiral; phantom A), metrics
  of /probe/pose/tracked against /truth/probe_pose as mean and std, and the detector's verdicts on these
  clean scans (:func:`classify_checks`). A **false alarm** is a check that declares divergence while the
  tracked pose it tested (``/probe/pose/raw`` at the check's time, the pose the detector compared) was in
  fact right: valid and within ``alarm_mm`` (5 mm) and ``alarm_deg`` (5 deg) of the truth. A **true alarm**
  is a diverged check while that pose was valid but wrong; a diverged check while the tracker had no pose
  ("tracker has no pose": the request for a first pose or a re-initialisation) is neither, and is counted
  as ``no_pose_checks``; a **missed** check is a consistent verdict on a wrong pose. Reported per scan and
  in total: ``false_alarms_per_5min`` (the goal: at most 1), ``true_alarms``, ``missed``, and the time
  without a pose (``no_pose_s``: stream seconds of missing /probe/pose/tracked after its first valid
  pose, and ``first_pose_s``; ``scans_without_pose`` counts the scans with no valid pose at all).
  ``alarms_all_per_min`` is the older count: every diverged check after the first consistent one.
* ``mode=recovery``: the chain on fault scans (``faults`` = occlusion,out-of-view,rapid, ``trials``
  default 10, cycling through them): whether the detector fired and whether tracking was back (valid,
  within 5 mm and 5 deg of the truth) within 1 s of the probe being visible again. A trial passes when it
  is back in time and either the detector fired or every tracked pose of the fault window was right
  (``tracking_lost`` false); ``not_right_in_fault_s`` says how long the fault window went without a right
  pose (a tracker that follows a rapid motion a few frames late, without losing the probe, has a
  fraction of a second there and no alarm: not passed by this rule). Recovery is live tracking coming
  back, so this mode runs the chain with ``track.backfill_s=0``: a backfilled pose (docs/tracking.md,
  "Backfill") is right, but it comes out only after the re-initialisation that made it, not when the
  probe is visible again. ``-o set=track.backfill_s=...`` overrides it.

Other options: ``seconds``, ``seeds``, ``trials``, ``first_seed`` (default 100: seeds unlike the tests'),
``resolution`` (default 640x480), ``alarm_mm`` / ``alarm_deg`` (5, 5: a right pose), ``keep=DIR`` (keep the
recordings there), ``recordings=DIR`` (use ``DIR/<mode>_<seed>.mcap`` (accuracy) or
``DIR/fault_<fault>_<seed>.mcap`` (recovery) where it exists instead of simulating again), ``only=S1,S2``
(recovery: run only the trials of these seeds), ``scans=MODE_SEED,...`` (accuracy: only these scans, e.g.
``linear_311,spiral_312``, instead of every mode for every seed), ``prior=1`` (accuracy, recovery: wire
``/probe/pose/raw`` into ``reinit.global``'s optional ``pose`` port where the pipeline does not),
``set=STAGE.PARAM=VALUE;...`` (accuracy, recovery: ``--set`` overrides for the chain), ``probe_mesh=FILE.stl``
(accuracy, recovery: simulate with ``--probe-mesh FILE`` and run the chain with ``--set probe.mesh=FILE``;
recordings given by ``recordings=`` must have been simulated with the same mesh: the bench cannot check).
Accuracy also reports, per scan, ``ARE_up_to_twin_deg`` (the mean rotation error of the valid tracked
poses against the truth or its 180-degree twin about the probe axis, whichever is nearer: what a probe
that looks the same turned half a turn can be tracked to) and ``twin_pct`` (% of the valid tracked poses
nearer the twin than the truth).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.cli.bench import BENCH_DIR, load_path
from mlrecon.errors import OptionError

REPO = Path(__file__).resolve().parents[1]
_pipeline = load_path(BENCH_DIR / "_pipeline.py")
# the tracking part of the default pipeline.yaml
CHAIN_YAML = _pipeline.pipeline_subset(_pipeline.TRACKING_STAGES)
METRICS = ("APE_mm", "ARE_deg", "MD_mm", "MRE_deg", "FDR_pct", "ADR_pct", "TD_mm")


def simulate(
    out: Path, mode: str, seed: int, seconds: float, resolution: str, faults: str = "", probe_mesh: str = ""
) -> Path:
    """Simulate one bench scan into ``out`` (``probe_mesh``: an STL for ``--probe-mesh``, "" the default)."""
    args = _pipeline.simulate_args(mode, seed, seconds, resolution, out, faults)
    _pipeline.run_mlrecon(*args, *(["--probe-mesh", probe_mesh] if probe_mesh else []))
    return out


def chain_yaml(wire_prior: bool = False) -> str:
    """The chain's graph: ``CHAIN_YAML``, with ``wire_prior`` also feeding the tracker's raw poses to
    ``reinit.global``'s optional ``pose`` port (its trusted prior for the 180-degree twin), a wiring that
    the default pipeline.yaml may lack."""
    if not wire_prior:
        return CHAIN_YAML
    import yaml

    graph = yaml.safe_load(CHAIN_YAML)
    for st in graph["stages"]:
        if st["uses"] == "reinit.global":
            st["inputs"].setdefault("pose", "/probe/pose/raw")
    return str(yaml.safe_dump(graph, sort_keys=False))


def run_chain(
    rec: Path,
    out: Path,
    workdir: Path,
    wire_prior: bool = False,
    overrides: str = "",
    probe_mesh: str = "",
) -> Path:
    """Run the chain on ``rec`` into ``out``; ``overrides``: ``STAGE.PARAM=VALUE`` settings separated by
    ``;``, passed on as ``--set``; ``probe_mesh``: the chain's ``probe.mesh`` ("" the default mesh)."""
    yaml = workdir / "chain.yaml"
    yaml.write_text(chain_yaml(wire_prior))
    sets = _pipeline.set_args(overrides)
    if probe_mesh:
        sets += ["--set", f"probe.mesh={Path(probe_mesh).resolve()}"]
    _pipeline.run_mlrecon("run", str(yaml), "--input", str(rec), "--output", str(out), *sets)
    return out


def _flag(opts: dict[str, Any], key: str) -> bool:
    return str(opts.get(key, "")).lower() in ("1", "true", "yes", "on")


def _poses(path: Path, channel: str) -> Any:
    from mlrecon.cli.eval_poses import load_pose_series

    return load_pose_series(path, channel)


def _checks(path: Path) -> list[tuple[int, Any]]:
    from mlrecon.io.mcap_io import read

    return [(t, p) for _c, t, p in read(path, ["/probe/divergence"])]


def _speed(opts: dict[str, Any], workdir: Path) -> dict[str, Any]:
    from mlrecon.io.mcap_io import read
    from mlrecon.runtime.stage import StageContext
    from mlrecon.stages.reinit import GlobalReinit
    from mlrecon.stages.segment import ReferenceSegmenter
    from mlrecon.stages.track import ICGTrackStage
    from mlrecon.track.global_search import global_search

    seconds = float(opts.get("seconds", 4 if opts.get("quick") else 10))
    rec = simulate(
        workdir / "speed.mcap",
        "linear",
        int(opts.get("first_seed", 100)),
        seconds,
        str(opts.get("resolution", "640x480")),
    )

    def make(cls: Any, name: str) -> Any:
        st = cls(
            {k: p.default for k, p in cls.params.items()},
            StageContext(name, np.random.default_rng(0), cache_dir=REPO / ".mlrecon-cache"),
        )
        st.setup()
        return st

    track, seg, reinit = (
        make(ICGTrackStage, "track"),
        make(ReferenceSegmenter, "segment"),
        make(GlobalReinit, "r"),
    )
    t_track, t_seg, t_search = [], [], []
    first_frame = first_pose = None
    first_search_s = float("nan")
    frames: dict[int, dict[str, Any]] = {}
    for topic, t, p in read(rec, ["/camera/calibration", "/camera/color", "/camera/depth"]):
        if topic == "/camera/calibration":
            for st in (track, seg, reinit):
                st.process("calibration", t, p)
            continue
        port = "color" if topic == "/camera/color" else "depth"
        frames.setdefault(t, {})[port] = p
        if len(frames[t]) < 2:
            continue
        fr = frames.pop(t)
        first_frame = t if first_frame is None else first_frame
        c, d = fr["color"], fr["depth"]
        s0 = time.perf_counter()
        seg.process("depth", t, d)
        mask = list(seg.process("color", t, c))[0].payload
        t_seg.append(time.perf_counter() - s0)
        if not track.tracker or not track.tracker.tracking:
            s0 = time.perf_counter()
            res = global_search(reinit.vm, reinit.mesh, mask.data, d.data, c.data, reinit.K)
            dt = time.perf_counter() - s0
            t_search.append(dt)
            if np.isnan(first_search_s):
                first_search_s = dt
            if res.T is not None and res.score >= reinit.pv["min_score"]:
                track.process("color", t, c)
                track.process("depth", t, d)
                track.reset_to(res.T, c.data, d.data)
                first_pose = t if first_pose is None else first_pose
            continue
        s0 = time.perf_counter()
        track.process("color", t, c)
        track.process("depth", t, d)
        t_track.append(time.perf_counter() - s0)
        if len(t_search) < 10 and len(t_track) % 10 == 0:  # baseline: tracking by detection
            s0 = time.perf_counter()
            global_search(reinit.vm, reinit.mesh, mask.data, d.data, c.data, reinit.K)
            t_search.append(time.perf_counter() - s0)
    tt, ts = np.array(t_track), np.array(t_seg)
    med_track = float(np.median(tt)) if tt.size else float("nan")
    return {
        "scan": {"mode": "linear", "seconds": seconds, "resolution": opts.get("resolution", "640x480")},
        "track_icg_ms": {
            "median": med_track * 1e3,
            "p99": float(np.percentile(tt, 99)) * 1e3 if tt.size else None,
            "frames": int(tt.size),
        },
        "track_icg_hz_median": 1.0 / med_track if tt.size else None,
        "segment_reference_ms": {
            "median": float(np.median(ts)) * 1e3,
            "p99": float(np.percentile(ts, 99)) * 1e3,
            "frames": int(ts.size),
        },
        "segment_reference_hz_median": 1.0 / float(np.median(ts)),
        "first_search_wall_s": first_search_s,
        "first_pose_stream_s": (first_pose - first_frame) * 1e-9 if first_pose is not None else None,
        "global_search_ms_median": float(np.median(t_search)) * 1e3 if t_search else None,
        "ratio_track_vs_search_per_frame": float(np.median(t_search)) / med_track
        if t_search and tt.size
        else None,
        "ratio_track_vs_30hz_budget": med_track / (1 / 30.0) if tt.size else None,
    }


def classify_checks(
    checks: list[tuple[int, Any]],
    raw: Any,
    truth: Any,
    alarm_m: float = 0.005,
    alarm_deg: float = 5.0,
) -> dict[str, int]:
    """Sort the detector's checks by whether the pose it tested was right (see the module docstring).

    Parameters
    ----------
    checks : list of (int, DivergenceCheck)
        Log time (ns) and check, in time order.
    raw : PoseSeries
        The tracker's unheld poses (``/probe/pose/raw``), the poses the detector compared.
    truth : PoseSeries
        ``/truth/probe_pose``.
    alarm_m, alarm_deg : float
        A pose within both of the truth is right (metres, degrees).

    Returns
    -------
    dict
        ``false_alarms`` (diverged, pose right), ``true_alarms`` (diverged, pose valid and wrong),
        ``no_pose_checks`` (diverged, tracker without a pose), ``missed`` (consistent, pose wrong),
        ``correct_rejections`` (consistent, pose right), ``not_visible`` (invalid checks), all counted
        after the first valid raw pose.
    """
    from mlrecon.eval.poses import interpolate_truth
    from mlrecon.geometry.transforms import rotation_angle

    out = dict.fromkeys(
        ("false_alarms", "true_alarms", "no_pose_checks", "missed", "correct_rejections", "not_visible"), 0
    )
    if len(raw) == 0 or not np.any(raw.valid):
        return out
    t_first = int(raw.t_ns[np.argmax(raw.valid)])
    index = {int(t): i for i, t in enumerate(raw.t_ns)}
    Tt, ok = interpolate_truth(truth, raw.t_ns)
    for t, c in checks:
        if t < t_first:
            continue
        if not c.valid:
            out["not_visible"] += 1
            continue
        i = index.get(int(t))
        if i is None or not raw.valid[i]:
            if c.diverged:
                out["no_pose_checks"] += 1
            continue
        if not ok[i]:
            continue
        e = float(np.linalg.norm(raw.T[i, :3, 3] - Tt[i, :3, 3]))
        a = float(np.degrees(rotation_angle(raw.T[i, :3, :3].T @ Tt[i, :3, :3])))
        right = e < alarm_m and a < alarm_deg
        key = (
            ("false_alarms" if right else "true_alarms")
            if c.diverged
            else ("correct_rejections" if right else "missed")
        )
        out[key] += 1
    return out


def twin_errors(est: Any, truth: Any) -> dict[str, float]:
    """Rotation error of a tracked pose series up to the 180-degree twin about the probe axis (z of {P}).

    Returns
    -------
    dict
        ``ARE_up_to_twin_deg``: mean over the valid poses of the smaller of the rotation errors of the pose
        and of its twin against the truth, degrees (NaN without a valid pose); ``twin_pct``: % of the valid
        poses nearer the truth as their twin.
    """
    from mlrecon.eval.poses import interpolate_truth
    from mlrecon.geometry.transforms import rotation_angle
    from mlrecon.track.twin import FLIP

    Tt, ok = interpolate_truth(truth, est.t_ns)
    sel = ok & est.valid
    if not np.any(sel):
        return {"ARE_up_to_twin_deg": float("nan"), "twin_pct": float("nan")}
    E, G = est.T[sel], Tt[sel]
    a = np.degrees(rotation_angle(np.swapaxes(E[:, :3, :3], 1, 2) @ G[:, :3, :3]))
    b = np.degrees(rotation_angle(np.swapaxes((E @ FLIP)[:, :3, :3], 1, 2) @ G[:, :3, :3]))
    return {"ARE_up_to_twin_deg": float(np.mean(np.minimum(a, b))), "twin_pct": float(100 * np.mean(b < a))}


def _no_pose_s(est: Any) -> tuple[float | None, float]:
    """(stream seconds from the first frame to the first valid pose or None, seconds of missing poses
    after it) of a tracked pose series (one pose per frame)."""
    if len(est) == 0 or not np.any(est.valid):
        return None, 0.0
    i0 = int(np.argmax(est.valid))
    dt = float(np.median(np.diff(est.t_ns))) * 1e-9 if len(est) > 1 else 0.0
    return (int(est.t_ns[i0]) - int(est.t_ns[0])) * 1e-9, float(np.sum(~est.valid[i0:])) * dt


def _accuracy(opts: dict[str, Any], workdir: Path) -> dict[str, Any]:
    from mlrecon.eval.poses import pose_metrics, summarize

    seeds = int(opts.get("seeds", 2 if opts.get("quick") else 5))
    seconds = float(opts.get("seconds", 5 if opts.get("quick") else 10))
    first = int(opts.get("first_seed", 100))
    mesh = str(opts.get("probe_mesh", ""))
    out: dict[str, Any] = {"seconds": seconds, "seeds": list(range(first, first + seeds)), "modes": {}}
    out["probe_mesh"] = mesh or "default"
    alarm_m = float(opts.get("alarm_mm", 5.0)) * 1e-3
    alarm_deg = float(opts.get("alarm_deg", 5.0))
    alarms, minutes = 0, 0.0
    totals: dict[str, float] = {}
    pairs = [
        (mode, seed)
        for mode in str(opts.get("modes", "linear,back-and-forth,spiral")).split(",")
        for seed in range(first, first + seeds)
    ]
    if opts.get("scans"):  # MODE_SEED,...: these scans only (e.g. one mode per seed)
        pairs = [(n.rsplit("_", 1)[0], int(n.rsplit("_", 1)[1])) for n in str(opts["scans"]).split(",") if n]
        out["seeds"] = sorted({s for _m, s in pairs})
    for mode in dict.fromkeys(m for m, _s in pairs):
        runs = []
        for seed in (s for m, s in pairs if m == mode):
            given = _pipeline.given_recording(
                opts,
                f"{mode}_{seed}",
                mode=mode,
                seed=seed,
                seconds=seconds,
                resolution=str(opts.get("resolution", "640x480")),
                faults="",
            )
            if given is not None:
                rec = given  # re-evaluate the chain on recordings simulated before
            else:
                rec = simulate(
                    workdir / f"{mode}_{seed}.mcap",
                    mode,
                    seed,
                    seconds,
                    str(opts.get("resolution", "640x480")),
                    probe_mesh=mesh,
                )
            res = run_chain(
                rec,
                workdir / f"{mode}_{seed}.out.mcap",
                workdir,
                _flag(opts, "prior"),
                str(opts.get("set", "")),
                mesh,
            )
            m = pose_metrics(_poses(res, "/probe/pose/tracked"), _poses(rec, "/truth/probe_pose"))
            m.update(twin_errors(_poses(res, "/probe/pose/tracked"), _poses(rec, "/truth/probe_pose")))
            checks = _checks(res)
            first_valid = next((t for t, c in checks if c.valid and not c.diverged), None)
            fa = sum(1 for t, c in checks if c.diverged and first_valid is not None and t > first_valid)
            alarms += fa
            minutes += seconds / 60.0
            m["alarms_all"] = fa
            est = _poses(res, "/probe/pose/tracked")
            cls = classify_checks(
                checks, _poses(res, "/probe/pose/raw"), _poses(rec, "/truth/probe_pose"), alarm_m, alarm_deg
            )
            first_s, no_pose_s = _no_pose_s(est)
            m.update(cls)
            m["first_pose_s"] = first_s
            m["no_pose_s"] = no_pose_s
            for k, v in (
                *cls.items(),
                ("no_pose_s", no_pose_s),
                ("scans_without_pose", int(first_s is None)),
            ):
                totals[k] = totals.get(k, 0) + v
            m["seed"] = seed
            runs.append(m)
            if not opts.get("keep"):
                if rec != given:
                    rec.unlink(missing_ok=True)
                res.unlink(missing_ok=True)
        keys = (*METRICS, "missing_pct", "ARE_up_to_twin_deg", "twin_pct")
        out["modes"][mode] = {"summary": summarize(runs, keys), "runs": runs}
    out["alarms_all_per_min"] = alarms / minutes if minutes else None
    out["false_alarms_per_5min"] = totals.get("false_alarms", 0) / minutes * 5.0 if minutes else None
    out["checks"] = totals
    out["scanned_min"] = minutes
    out["alarm_definition"] = (
        f"false alarm: diverged check while /probe/pose/raw was within {alarm_m * 1e3:g} mm and "
        f"{alarm_deg:g} deg of the truth; true alarm: diverged while valid and wrong; no_pose_checks: "
        "diverged while the tracker had no pose"
    )
    out["goal"] = "APE_mm < 1.5 and ARE_deg < 1 per mode; false_alarms_per_5min <= 1"
    return out


def _recovery(opts: dict[str, Any], workdir: Path) -> dict[str, Any]:
    from mlrecon.eval.poses import interpolate_truth
    from mlrecon.geometry.transforms import rotation_angle
    from mlrecon.io.mcap_io import read, read_metadata

    faults = str(opts.get("faults", "occlusion,out-of-view,rapid")).split(",")
    trials = int(opts.get("trials", 3 if opts.get("quick") else 10))
    seconds = float(opts.get("seconds", 8 if opts.get("quick") else 10))
    first = int(opts.get("first_seed", 100))
    only = {int(s) for s in str(opts["only"]).split(",") if s} if opts.get("only") else None
    results = []
    for k in range(trials):
        fault = faults[k % len(faults)]
        seed = first + k
        if only is not None and seed not in only:
            continue
        name = f"fault_{fault}_{seed}"
        given = _pipeline.given_recording(
            opts,
            name,
            mode="linear",
            seed=seed,
            seconds=seconds,
            resolution=str(opts.get("resolution", "640x480")),
            faults=fault,
        )
        if given is not None:
            rec = given  # re-run the chain on a recording simulated before
        else:
            rec = simulate(
                workdir / f"{name}.mcap",
                "linear",
                seed,
                seconds,
                str(opts.get("resolution", "640x480")),
                fault,
                str(opts.get("probe_mesh", "")),
            )
        res = run_chain(
            rec,
            workdir / f"{name}.out.mcap",
            workdir,
            _flag(opts, "prior"),
            ";".join(["track.backfill_s=0", str(opts.get("set", ""))]),
            str(opts.get("probe_mesh", "")),
        )
        events = json.loads(read_metadata(rec)["scene"].get("fault_events", "[]"))
        vis = [(t, float(p.value)) for _c, t, p in read(rec, ["/truth/probe_visibility"])]
        est, truth = _poses(res, "/probe/pose/tracked"), _poses(rec, "/truth/probe_pose")
        Tt, ok = interpolate_truth(truth, est.t_ns)
        good = ok & est.valid
        e = np.linalg.norm(est.T[:, :3, 3] - Tt[:, :3, 3], axis=1)
        a = np.degrees(rotation_angle(np.swapaxes(est.T[:, :3, :3], 1, 2) @ Tt[:, :3, :3]))
        good &= (e < 0.005) & (a < 5.0)
        checks = _checks(res)
        for ev in events:
            t1 = int(ev["t1"] * 1e9)
            t0 = int(ev["t0"] * 1e9)
            # visible again: after the last frame of the fault window whose visible fraction is under half
            # the scan's median (the hand hides part of the probe all along); t1 if it never drops
            v_med = float(np.median([v for _t, v in vis])) if vis else 1.0
            low = [t for t, v in vis if t0 <= t <= t1 + 1_000_000_000 and v < 0.5 * v_med]
            t_vis = next((t for t, _v in vis if t > low[-1]), t1) if low else t1
            fired = any(c.diverged for t, c in checks if t0 <= t <= t_vis + 1_000_000_000)
            back = next((int(t) for t, g in zip(est.t_ns, good, strict=True) if g and t >= t_vis), None)
            in_fault = (est.t_ns >= t0) & (est.t_ns < t_vis)
            lost_accuracy = bool(np.any(~good[in_fault]))
            dt = float(np.median(np.diff(est.t_ns))) * 1e-9 if len(est) > 1 else 0.0
            recovered = back is not None and back - t_vis <= 1_000_000_000
            results.append(
                {
                    "trial": k,
                    "fault": ev["kind"],
                    "seed": seed,
                    "t0_s": ev["t0"],
                    "t1_s": ev["t1"],
                    "visible_again_s": t_vis * 1e-9,
                    "detector_fired": fired,
                    "tracking_lost": lost_accuracy,
                    # seconds of frames in the fault window without a right tracked pose
                    "not_right_in_fault_s": float(np.sum(~good[in_fault])) * dt,
                    "back_after_s": (back - t_vis) * 1e-9 if back is not None else None,
                    "recovered": recovered,
                    "passed": recovered and (fired or not lost_accuracy),
                }
            )
        if not opts.get("keep"):
            if rec != given:
                rec.unlink(missing_ok=True)
            res.unlink(missing_ok=True)
    return {
        "trials": trials,
        "events": results,
        "passed": sum(r["passed"] for r in results),
        "of": len(results),
        "goal": "detector fires and tracking back within 1 s, 10 of 10",
    }


def run(options: dict[str, Any]) -> dict[str, Any]:
    mode = str(options.get("mode", "speed"))
    keep = options.get("keep")
    with tempfile.TemporaryDirectory(prefix="bench_track_") as tmp:
        workdir = Path(str(keep)) if keep and keep not in ("1", "true") else Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        if mode == "speed":
            res = _speed(options, workdir)
        elif mode == "accuracy":
            res = _accuracy(options, workdir)
        elif mode == "recovery":
            res = _recovery(options, workdir)
        else:
            raise OptionError(f"mode must be speed, accuracy or recovery, got {mode!r}")
        res["bench_wall_s"] = time.perf_counter() - t0
        res["mode"] = mode
        return res
