"""Reconstruction protocol on simulated phantoms A, B and C: estimated-pose volume vs true-pose volume.

Per phantom, ``trials`` simulated scans (seeds ``first_seed``, ``first_seed + 1``, ...; default 700: seeds
no test or other bench uses), each:

1. ``mlrecon simulate`` (camera ``resolution``, default 640x480; the simulator's B-mode, 256 x 270 pixels
   of 0.148 mm at 20 Hz) with the phantom's scan plan (``PLAN``): A and B a linear sweep along the phantom
   (the lesions of A are spread along x, the vessels of B run along x, so one sweep crosses them), C a
   spiral out from the dome's top (its lesions sit in two rows either side of it and a linear sweep would
   cross only one row);
2. the default pipeline, ``mlrecon run pipeline.yaml --input REC --output OUT``, which compounds the refined
   poses into ``OUT.volume.nrrd``;
3. ``mlrecon compound --input REC --pose-channel /truth/probe_pose --calibration-channel
   /truth/image_to_probe``: the same frames with the true poses and the true calibration;
4. per structure (:mod:`mlrecon.eval.volume`): the estimated-pose volume against the true-pose volume (the
   paper's protocol, ``est_vs_true``), and each against the truth labels (``est_vs_labels``,
   ``true_vs_labels``);
5. the truth label slices (/truth/labels) compounded with the estimated and with the true poses
   (:mod:`mlrecon.compound.labels`): ``labels_est_vs_true`` isolates the pose error from the segmentation,
   ``labels_true_vs_labels`` shows what the compounding grid alone costs;
6. the tracked and refined pose accuracy (:func:`mlrecon.eval.poses.pose_metrics`) and the error of the
   B-mode frames themselves (``frame_error_mm``: mean and max over frames of the mean distance between the
   frame's pixels placed by the estimated pose and calibration and by the true ones), so a failure can be
   attributed to tracking or to compounding / segmentation.

Result: per phantom, per comparison, the structures of every trial with Dice, HD95, ASD and size error, their
mean / min (Dice) and mean / max (distances) over all structures of all trials, and ``pass`` (every structure
Dice >= 0.85 and ASD < 1 mm). ``pass_all`` is the paper's protocol (``est_vs_true``) on every phantom.

Options (``-o KEY=VALUE``): ``trials`` (3; quick 1), ``first_seed`` (700), ``phantoms`` (A,B,C),
``resolution`` (640x480), ``mode_A`` / ``seconds_A`` etc. (override the plan), ``probe_mesh`` (an STL for
simulator and pipeline), ``set`` (``KEY=VALUE;KEY=VALUE``: ``--set`` overrides for the pipeline's run, as
in ``bench track``), ``keep=DIR`` (work there and keep the recordings and volumes; outputs already there
are reused, so a second run only re-evaluates: give each ``set`` its own folder), ``workdir=DIR``
(scratch, emptied per trial; default a temporary folder).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.cli.bench import BENCH_DIR, load_path

REPO = Path(__file__).resolve().parents[1]
_pipeline = load_path(BENCH_DIR / "_pipeline.py")
# phantom -> (scan mode, seconds): see the module docstring for why.
PLAN: dict[str, tuple[str, float]] = {"A": ("linear", 10.0), "B": ("linear", 8.0), "C": ("spiral", 12.0)}
DICE_MIN, ASD_MAX_MM = 0.85, 1.0
COMPARISONS = (
    "est_vs_true",
    "est_vs_true_unregistered",
    "est_vs_labels",
    "true_vs_labels",
    "labels_est_vs_true",
    "labels_est_vs_true_registered",
    "labels_true_vs_labels",
)


def _frame_error(T_est: np.ndarray, T_true: np.ndarray, ok: np.ndarray, w: int, h: int) -> dict[str, float]:
    """Mean / max over frames of the mean pixel displacement (mm) between two image-to-camera pose sets."""
    if not np.any(ok):
        return {"mean": float("nan"), "max": float("nan")}
    u, v = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 9))
    px = np.stack([u.ravel(), v.ravel(), np.zeros(u.size), np.ones(u.size)], axis=0)  # (4, 81)
    a = np.einsum("nij,jk->nik", T_est[ok], px)[:, :3]
    b = np.einsum("nij,jk->nik", T_true[ok], px)[:, :3]
    e = np.linalg.norm(a - b, axis=1).mean(axis=1) * 1e3
    return {"mean": float(e.mean()), "max": float(e.max())}


def _rigid_summary(T: np.ndarray, vol: Any, cov: np.ndarray) -> dict[str, float]:
    """Size of a registration correction: rotation (deg) and mean displacement of the covered voxels (mm)."""
    from mlrecon.eval.volume import voxel_to_world
    from mlrecon.geometry.transforms import rotation_angle

    z, y, x = np.nonzero(cov[::4, ::4, ::4])
    p = voxel_to_world(vol) @ np.stack([4 * x, 4 * y, 4 * z, np.ones_like(x)]).astype(float)
    d = np.linalg.norm((T @ p - p)[:3], axis=0)
    return {
        "rotation_deg": float(np.degrees(rotation_angle(T[:3, :3]))),
        "displacement_mean_mm": float(d.mean() * 1e3) if d.size else 0.0,
    }


def _swept_fractions(truth: np.ndarray, cov_est: np.ndarray, cov_true: np.ndarray) -> dict[str, Any]:
    """Per truth component: the fraction of its voxels within one voxel of a pixel hit (not only hole-filled)
    in the estimated-pose and the true-pose volume (a tracking loss leaves structures half swept)."""
    from scipy import ndimage

    from mlrecon.eval.volume import STRUCTURES

    k = np.ones((3, 3, 3), bool)
    he = ndimage.binary_dilation(cov_est > 0, structure=k)
    ht = ndimage.binary_dilation(cov_true > 0, structure=k)
    out: dict[str, Any] = {}
    for cls, name in STRUCTURES.items():
        tl, n = ndimage.label(truth == cls, structure=k)
        for comp, box in enumerate(ndimage.find_objects(tl), start=1):
            if box is None:
                continue
            m = tl[box] == comp
            out[f"{name}{comp}"] = {
                "est": round(float(he[box][m].mean()), 3),
                "true": round(float(ht[box][m].mean()), 3),
            }
    return out


def _label_comparison(rec_path: Path, out_path: Path, truth_vol: Any, T_reg: np.ndarray) -> dict[str, Any]:
    """Label slices compounded with estimated and true poses; their per-structure comparisons."""
    from mlrecon.compound.grid import grid_from_frames
    from mlrecon.compound.labels import compound_labels
    from mlrecon.compound.recording import image_to_camera, read_recording
    from mlrecon.eval.volume import STRUCTURES, evaluate_label_volumes, resample_labels
    from mlrecon.runtime.messages import Volume

    true_rec = read_recording(
        rec_path,
        image_channel="/truth/labels",
        pose_channel="/truth/probe_pose",
        calibration_channel="/truth/image_to_probe",
    )
    est_rec = read_recording(
        out_path,
        image_channel="/us/image",
        pose_channel="/probe/pose/refined",
        calibration_channel="/calibration/image_to_probe",
    )
    if not np.array_equal(est_rec.frame_times_ns, true_rec.frame_times_ns):
        raise RuntimeError(f"{out_path}: /us/image times differ from /truth/labels of {rec_path}")
    est_rec.frames = true_rec.frames  # the label slices, posed by the pipeline's refined poses
    T_t, ok_t, _, _ = image_to_camera(true_rec, 0.1)
    T_e, ok_e, _, _ = image_to_camera(est_rec, 0.1)
    ok = ok_t & ok_e
    h, w = true_rec.frames.shape[1:]
    grid = grid_from_frames(np.concatenate([T_t[ok_t], T_e[ok]]), w, h, np.full(3, 0.0005), max_extent=1.0)
    classes = [c for c in STRUCTURES if np.any(true_rec.frames == c)]
    from mlrecon.cli.compound import _backend

    be = _backend("auto", False)
    lv_t = compound_labels(true_rec.frames[ok], T_t[ok], grid, classes, backend=be)
    # all frames with the true poses, for what the compounding grid alone costs
    lv_all = compound_labels(true_rec.frames[ok_t], T_t[ok_t], grid, classes, backend=be)
    lv_e = compound_labels(true_rec.frames[ok], T_e[ok], grid, classes, backend=be)
    target = Volume(np.zeros(grid.shape, np.uint8), grid.spacing, np.asarray(grid.origin, float))
    from mlrecon.cli.eval_volume import phantom_pose

    truth = resample_labels(truth_vol, target, phantom_pose(rec_path))
    sp = np.asarray(grid.spacing, float)
    # the estimated-pose label volume moved by the intensity volumes' registration
    from mlrecon.eval.volume import resample_volume

    moved = {
        c: resample_volume(Volume(m.astype(np.uint8), target.spacing, target.origin), target, T_reg) > 0
        for c, m in lv_e.masks.items()
    }
    moved_cov = (
        resample_volume(Volume(lv_e.covered.astype(np.uint8), target.spacing, target.origin), target, T_reg)
        > 0
    )
    return {
        "labels_est_vs_true_registered": evaluate_label_volumes(
            moved, moved_cov, truth, sp, reference=lv_t.masks, reference_covered=lv_t.covered
        ),
        "labels_est_vs_true": evaluate_label_volumes(
            lv_e.masks, lv_e.covered, truth, sp, reference=lv_t.masks, reference_covered=lv_t.covered
        ),
        "labels_true_vs_labels": evaluate_label_volumes(lv_all.masks, lv_all.covered, truth, sp),
        "frame_error_mm": _frame_error(T_e, T_t, ok, w, h),
        "frames_scored": int(ok.sum()),
    }


def _trial(phantom: str, seed: int, opts: dict[str, Any], workdir: Path) -> dict[str, Any]:
    from mlrecon.cli.eval_volume import phantom_pose
    from mlrecon.cli.run_report import pose_report
    from mlrecon.eval.volume import (
        evaluate,
        labels_path_for,
        register_rigid,
        resample_labels,
        resample_volume,
    )
    from mlrecon.io.volume_io import coverage_path, read_volume
    from mlrecon.runtime.messages import Volume

    mode, seconds = PLAN[phantom]
    mode = str(opts.get(f"mode_{phantom}", mode))
    seconds = float(opts.get(f"seconds_{phantom}", seconds))
    rec = workdir / f"{phantom}_{seed}.mcap"
    out = workdir / f"{phantom}_{seed}.out.mcap"
    true_vol = workdir / f"{phantom}_{seed}.true.nrrd"
    pipe_vol = out.with_name(out.name.split(".")[0] + ".volume.nrrd")  # where sink.volume writes it
    est_vol = workdir / f"{phantom}_{seed}.est.nrrd"
    mesh = opts.get("probe_mesh")
    t0 = time.perf_counter()
    sim = ["simulate", "--mode", mode, "--phantom", phantom, "--seconds", str(seconds), "--seed", str(seed)]
    resolution = str(opts.get("resolution", "640x480"))
    sim += ["--resolution", resolution, "--out", str(rec)]
    if mesh:
        sim += ["--probe-mesh", str(mesh)]
    if rec.is_file():
        why = _pipeline.recording_mismatch(
            rec, mode=mode, phantom=phantom, seed=seed, seconds=seconds, resolution=resolution, faults=""
        )
        if why:  # a kept recording of another scan: simulate this one (and run the chain on it) again
            print(f"reconstruction: {why}: simulating it again", file=sys.stderr, flush=True)
            for stale in (rec, out, true_vol, pipe_vol, est_vol):
                stale.unlink(missing_ok=True)
    if not rec.is_file():
        _pipeline.run_mlrecon(*sim)
    run = ["run", str(REPO / "pipeline.yaml"), "--input", str(rec), "--output", str(out)]
    if mesh:
        run += ["--set", f"probe.mesh={mesh}"]
    run += _pipeline.set_args(str(opts.get("set", "")))
    if not (out.is_file() and pipe_vol.is_file()):
        est_vol.unlink(missing_ok=True)
        try:
            _pipeline.run_mlrecon(*run)
        except RuntimeError:
            out.unlink(missing_ok=True)  # never reuse a partial run
            pipe_vol.unlink(missing_ok=True)
            raise
    # The refined poses of OUT compounded again with the compound stage's settings, for the coverage (hit
    # count) volume the pipeline does not write; checked against the pipeline's volume below.
    for src, dst, ch, cal in (
        (rec, true_vol, "/truth/probe_pose", "/truth/image_to_probe"),
        (out, est_vol, "/probe/pose/refined", "/calibration/image_to_probe"),
    ):
        if not dst.is_file():
            _pipeline.run_mlrecon(
                "compound", "--input", str(src), "--out", str(dst), "--pose-channel", ch,
                "--calibration-channel", cal, "--json",
            )  # fmt: skip
    labels = read_volume(labels_path_for(rec))
    T_C_Ph = phantom_pose(rec)
    ve, vt, vp = read_volume(est_vol), read_volume(true_vol), read_volume(pipe_vol)
    cov_t = read_volume(coverage_path(true_vol)).data
    cov_e = read_volume(coverage_path(est_vol)).data
    truth_e = resample_labels(labels, ve, T_C_Ph)
    truth_t = resample_labels(labels, vt, T_C_Ph)
    res: dict[str, Any] = {"phantom": phantom, "seed": seed, "mode": mode, "seconds": seconds}
    res["pipeline_volume_within_1"] = (
        float(np.mean(np.abs(vp.data.astype(int) - ve.data.astype(int)) <= 1))
        if vp.data.shape == ve.data.shape
        else None
    )
    T_reg = register_rigid(ve, vt, moving_coverage=cov_e, fixed_coverage=cov_t)
    res["registration"] = _rigid_summary(T_reg, vt, cov_t)

    def on_true_grid(T: np.ndarray | None) -> tuple[Volume, np.ndarray]:
        data = resample_volume(ve, vt, T)
        cov = resample_volume(Volume(cov_e, ve.spacing, ve.origin, ve.direction), vt, T)
        return Volume(data, vt.spacing, vt.origin, vt.direction), cov

    reg, reg_cov = on_true_grid(T_reg)
    raw, raw_cov = on_true_grid(None)
    res["est_vs_true"] = evaluate(reg, truth_t, coverage=reg_cov, reference=vt.data, reference_coverage=cov_t)
    res["est_vs_true_unregistered"] = evaluate(
        raw, truth_t, coverage=raw_cov, reference=vt.data, reference_coverage=cov_t
    )
    res["est_vs_labels"] = evaluate(ve, truth_e, coverage=cov_e)
    res["true_vs_labels"] = evaluate(vt, truth_t, coverage=cov_t)
    swept = _swept_fractions(truth_t, raw_cov, cov_t)
    names = {f"{m.name}{m.component}" for m in res["est_vs_true"] + res["est_vs_true_unregistered"]}
    res["swept"] = {k: v for k, v in swept.items() if k in names}
    res.update(_label_comparison(rec, out, labels, T_reg))
    poses = pose_report(out, rec)
    res["poses"] = {
        ch.rsplit("/", 1)[-1]: {k: poses[ch].get(k) for k in ("APE_mm", "ARE_deg", "MD_mm", "missing_pct")}
        for ch in poses
    }
    res["seconds_wall"] = round(time.perf_counter() - t0, 1)
    for c in COMPARISONS:
        res[c] = [
            {
                "structure": f"{m.name}{m.component}",
                "dice": round(m.dice, 4),
                "hd95_mm": round(m.hausdorff95_mm, 3),
                "asd_mm": round(m.asd_mm, 3),
                "size_error_mm": [round(v, 2) for v in m.size_error_mm],
            }
            for m in res[c]
        ]
    if not opts.get("keep"):
        for p in workdir.glob(f"{phantom}_{seed}*"):
            p.unlink(missing_ok=True)
    return res


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    if not rows:
        return {"n": 0, "pass": False}
    d = np.array([r["dice"] for r in rows])
    a = np.array([r["asd_mm"] for r in rows])
    h = np.array([r["hd95_mm"] for r in rows])
    s = np.array([np.max(np.abs(r["size_error_mm"])) for r in rows])
    return {
        "n": len(rows),
        "dice_mean": round(float(d.mean()), 4),
        "dice_min": round(float(d.min()), 4),
        "asd_mean_mm": round(float(a.mean()), 3),
        "asd_max_mm": round(float(a.max()), 3),
        "hd95_mean_mm": round(float(h.mean()), 3),
        "hd95_max_mm": round(float(h.max()), 3),
        "size_error_abs_mean_mm": round(float(s.mean()), 2),
        "size_error_abs_max_mm": round(float(s.max()), 2),
        "pass": bool(np.all(d >= DICE_MIN) and np.all(a < ASD_MAX_MM)),
    }


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick"))
    trials = int(options.get("trials", 1 if quick else 3))
    first = int(options.get("first_seed", 700))
    phantoms = [p.strip() for p in str(options.get("phantoms", "A,B,C")).split(",") if p.strip()]
    base = options.get("keep") or options.get("workdir")
    tmp = None if base else tempfile.TemporaryDirectory(prefix="mlrecon_recon_")
    workdir = Path(str(base)) if base else Path(tmp.name)  # type: ignore[union-attr]
    workdir.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {
        "protocol": "estimated-pose volume vs true-pose volume per structure (est_vs_true); pass: every "
        f"structure Dice >= {DICE_MIN} and ASD < {ASD_MAX_MM} mm",
        "plan": {
            p: {
                "mode": options.get(f"mode_{p}", PLAN[p][0]),
                "seconds": float(options.get(f"seconds_{p}", PLAN[p][1])),
            }
            for p in phantoms
        },
        "resolution": str(options.get("resolution", "640x480")),
        "phantoms": {},
    }
    try:
        for ph in phantoms:
            trials_out = []
            for k in range(trials):
                seed = first + k
                print(f"bench reconstruction: phantom {ph} seed {seed}", file=sys.stderr, flush=True)
                try:
                    trials_out.append(_trial(ph, seed, options, workdir))
                except RuntimeError as e:  # a failed run is reported, not hidden; the others go on
                    trials_out.append({"phantom": ph, "seed": seed, "error": str(e)[-600:]})
            ok = [t for t in trials_out if "error" not in t]
            summary = {c: _summary([r for t in ok for r in t[c]]) for c in COMPARISONS}
            summary["trials_failed"] = len(trials_out) - len(ok)
            out["phantoms"][ph] = {"summary": summary, "trials": trials_out}
    finally:
        if tmp is not None:
            tmp.cleanup()
    out["pass_all"] = all(
        v["summary"]["est_vs_true"]["pass"] and not v["summary"]["trials_failed"]
        for v in out["phantoms"].values()
    )
    out["pass_labels_all"] = all(v["summary"]["labels_est_vs_true"]["pass"] for v in out["phantoms"].values())
    return out


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run({})))
