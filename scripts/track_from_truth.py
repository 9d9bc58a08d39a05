"""The ICG tracker alone, started at the true pose of a recording's first frame (or at it turned about the
probe's long axis), scored against /truth/probe_pose; optionally each term's one-frame Gauss-Newton step at
the true pose of every frame (the bias of the terms).

Usage::

    python scripts/track_from_truth.py REC.mcap [REC.mcap ...] [--turn-deg 10] [--terms] [--json OUT]

It uses the configuration of the ``track.icg`` stage with its default parameters (and the stage's
rotation-speed gate). Development tool, not part of the pipeline.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.eval.poses import PoseSeries, interpolate_truth, pose_metrics
from mlrecon.geometry.transforms import rotation_angle
from mlrecon.io.mcap_io import read
from mlrecon.render.mesh import make_linear_probe
from mlrecon.stages.track import ICGTrackStage, contour_refined_view_model, icg_config
from mlrecon.track.frame_check import blank_color
from mlrecon.track.icg import (
    ICGConfig,
    ICGTracker,
    centred_adjoint,
    centred_deviation,
    centred_step,
    depth_correspondences,
    depth_system,
    projection_jacobian,
)
from mlrecon.track.projection import project
from mlrecon.track.view_model import cached_view_model

CACHE = Path(".mlrecon-cache")


def stage_config(**over: Any) -> ICGConfig:
    """``ICGConfig`` as the ``track.icg`` stage builds it from its default parameters, with ``over``."""
    cfg = icg_config({k: p.default for k, p in ICGTrackStage.params.items()})
    return dataclasses.replace(cfg, **over)


def view_model(n_views: int = 0) -> Any:
    """The stage's view model (contour points from ``VM_CONTOUR_SIZE`` pixels, default 480; 240 = the
    view model before session 7)."""
    n = n_views or int(os.environ.get("N_VIEWS", "500"))
    size = int(os.environ.get("VM_CONTOUR_SIZE", "480"))
    if "VM_SEED" in os.environ:  # another draw of the 240-pixel model's points (a null comparison)
        seed = int(os.environ["VM_SEED"])
        return cached_view_model(
            make_linear_probe(), CACHE, n_views=n, n_surface=200, n_contour=200, seed=seed
        )
    return contour_refined_view_model(make_linear_probe(), CACHE, n, 200, size)


def frames(path: str) -> tuple[np.ndarray, list[tuple[int, np.ndarray, np.ndarray]], PoseSeries]:
    """K, [(t, color, depth)], truth."""
    K = None
    col: dict[int, np.ndarray] = {}
    dep: dict[int, np.ndarray] = {}
    truth = []
    for topic, t, m in read(
        path, ["/camera/color", "/camera/depth", "/camera/calibration", "/truth/probe_pose"]
    ):
        if topic == "/camera/calibration":
            K = np.asarray(m.K, float)
        elif topic == "/camera/color":
            col[t] = m.data
        elif topic == "/camera/depth":
            dep[t] = m.data
        else:
            truth.append((t, np.asarray(m.T, float), bool(m.valid)))
    assert K is not None
    ts = sorted(set(col) & set(dep))
    return K, [(t, col[t], dep[t]) for t in ts], PoseSeries.from_samples(truth)


def term_steps(tr: ICGTracker, T: np.ndarray, color: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
    """One Gauss-Newton step (twist about the model centre, model axes) of each term alone at pose ``T``,
    with the last pass's radius and scale (the finest), damped like the tracker's step (no motion prior)."""
    cfg = tr.cfg
    k = cfg.n_passes - 1
    radius = cfg.depth_radii_m[min(k, len(cfg.depth_radii_m) - 1)]
    scale = cfg.region_scales_px[min(k, len(cfg.region_scales_px) - 1)]
    lam = np.diag([cfg.centred_tikhonov_trans] * 3 + [cfg.centred_tikhonov_rot] * 3)
    A = centred_adjoint(T, tr.vm.center)
    sp, sn, cp, cn = tr._view_points(T)
    q, ok, _, _ = depth_correspondences(sp, sn, depth, tr.K, radius, cfg.occlusion_m)
    systems: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    systems["depth"] = depth_system(sp[ok], sn[ok], q[ok], cfg.depth_sigma_m)
    H = np.zeros((6, 6))
    g = np.zeros(6)
    if tr.hist.initialized:
        c0, e0, mu, var, rok, n_r = tr._region_system(color, cp, cn, scale, depth, sp)
        if n_r:
            pc = cp[rok]
            x = project(tr.K, pc)
            r = np.sum(e0[rok] * (x - c0[rok]), axis=1) - mu[rok]
            J = np.einsum("ni,nij->nj", e0[rok], projection_jacobian(tr.K, pc))
            wr = cfg.region_weight / np.maximum(var[rok], cfg.region_sigma_min_px**2)
            H, g = (J * wr[:, None]).T @ J, (J * wr[:, None]).T @ r
    systems["region"] = (H, g)
    Ha, ga = np.zeros((6, 6)), np.zeros(6)
    if tr.attached is not None:
        (a_p, a_n), a_q, aw = tr._attached_correspondences(tr.attached.points(), T, depth, radius)
        if len(a_q):
            R, t = T[:3, :3], T[:3, 3]
            w = aw * (cfg.depth_sigma_m / cfg.attached_sigma_m) ** 2
            Ha, ga = depth_system(a_p @ R.T + t, a_n @ R.T, a_q, cfg.depth_sigma_m, w)
    systems["attached"] = (Ha, ga)
    systems["probe"] = (systems["depth"][0] + H, systems["depth"][1] + g)
    systems["all"] = (systems["probe"][0] + Ha, systems["probe"][1] + ga)
    out = {}
    for name, (Hs, gs) in systems.items():
        Hc = A.T @ Hs @ A
        out[name] = -np.linalg.solve(Hc + lam, A.T @ gs)
        out[name + "_info_rz"] = np.array([Hc[5, 5]])
    return out


def run(
    path: str,
    turn_deg: float = 0.0,
    terms: bool = False,
    cfg: ICGConfig | None = None,
    oracle: bool = False,
) -> dict[str, Any]:
    """Track ``path`` from its first true pose (turned ``turn_deg`` about the probe axis); with ``terms``
    each term's step at the true pose of every frame; with ``oracle`` the tracker is put back at the true
    pose after every frame and learns (attached surface, histograms) there (the terms' bias with a right
    model)."""
    K, fr, truth = frames(path)
    vm = view_model()
    tr = ICGTracker(vm, K, cfg or stage_config())
    oracle_T: list[np.ndarray] = []
    if oracle:
        upd, hist = tr.attached.update if tr.attached is not None else None, tr._update_histograms

        def att_update(T: np.ndarray, *a: Any, **k: Any) -> None:
            assert upd is not None
            upd(oracle_T[0] if oracle_T else T, *a, **k)

        def hist_update(color: np.ndarray, rate: float, *a: Any, **k: Any) -> None:
            T = tr.T
            if oracle_T:
                tr.T = oracle_T[0]
            hist(color, rate, *a, **k)
            tr.T = T

        if tr.attached is not None:
            tr.attached.update = att_update  # type: ignore[method-assign]
        tr._update_histograms = hist_update  # type: ignore[method-assign]
    t0, c0, d0 = fr[0]
    Tt, ok = interpolate_truth(truth, np.array([t0]))
    T_start = centred_step(Tt[0], np.array([0, 0, 0, 0, 0, np.radians(turn_deg)]), vm.center)
    tr.reset(T_start, c0, d0)
    max_speed = np.radians(360.0)
    samples = [(t0, T_start, True)]
    last_t = t0
    axis_err = []
    steps: dict[str, list[np.ndarray]] = {}
    ms = []
    for t, color, depth in fr[1:]:
        Ttr, okt = interpolate_truth(truth, np.array([t]))
        if oracle and okt[0] and tr.T is not None:
            oracle_T[:] = [Ttr[0]]
            tr.T = Ttr[0].copy()
        if terms and tr.T is not None and okt[0]:
            for k, v in term_steps(tr, Ttr[0], color, depth).items():
                steps.setdefault(k, []).append(v)
        if not tr.tracking or blank_color(color):
            samples.append((t, np.eye(4), False))
            continue
        T_prev = tr.T.copy()
        dt = min(max((t - last_t) * 1e-9, 1e-3), 0.5)
        s = time.perf_counter()
        res = tr.track(color, depth, dt)
        ms.append(1e3 * (time.perf_counter() - s))
        if not res.valid:
            samples.append((t, np.eye(4), False))
            continue
        if float(rotation_angle(T_prev[:3, :3].T @ res.T[:3, :3])) > max_speed * dt:
            tr.T = T_prev
            tr.forget_motion()
            samples.append((t, np.eye(4), False))
            continue
        last_t = t
        samples.append((t, res.T, True))
        if okt[0]:
            axis_err.append(np.degrees(centred_deviation(res.T, Ttr[0], vm.center)[5]))
    est = PoseSeries.from_samples(samples)
    m = pose_metrics(est, truth)
    out: dict[str, Any] = {
        "rec": Path(path).stem,
        "turn_deg": turn_deg,
        "ARE": float(m["ARE_deg"]),
        "APE": float(m["APE_mm"]),
        "missing_pct": float(m["missing_pct"]),
        "axis_err_mean": float(np.mean(axis_err)) if axis_err else float("nan"),
        "axis_err_final": float(axis_err[-1]) if axis_err else float("nan"),
        "axis_err": [round(float(a), 3) for a in axis_err],
        "ms_median": float(np.median(ms)) if ms else float("nan"),
        "conflicts": tr.attached_conflicts,
    }
    if terms:
        for k, v in steps.items():
            a = np.array(v)
            if k.endswith("_info_rz"):
                out[k] = float(np.median(a[:, 0]))
            else:
                rz = np.degrees(a[:, 5])
                out["step_rz_" + k] = [round(float(x), 3) for x in rz]
                out["step_rz_mean_" + k] = float(np.mean(rz))
                out["step_rz_std_" + k] = float(np.std(rz))
                out["step_t_mean_" + k] = (1e3 * a[:, :3].mean(axis=0)).round(3).tolist()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("recs", nargs="+")
    ap.add_argument("--turn-deg", type=float, default=0.0)
    ap.add_argument("--terms", action="store_true")
    ap.add_argument("--oracle", action="store_true")
    ap.add_argument("--json")
    ap.add_argument("--set", action="append", default=[], help="ICGConfig field=value")
    a = ap.parse_args(argv)
    over = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        over[k] = type(getattr(ICGConfig, k))(eval(v))
    res = []
    for r in a.recs:
        o = run(r, a.turn_deg, a.terms, stage_config(**over), a.oracle)
        res.append(o)
        print(
            f"{o['rec']:22s} turn {a.turn_deg:4.1f}  ARE {o['ARE']:6.2f}  APE {o['APE']:6.2f}  "
            f"miss {o['missing_pct']:5.1f}  axis mean {o['axis_err_mean']:6.2f} "
            f"final {o['axis_err_final']:6.2f}"
            f"  {o['ms_median']:5.1f} ms  conflicts {o['conflicts']}"
            + (
                "  steps rz "
                + " ".join(
                    f"{k}={o['step_rz_mean_' + k]:+.2f}"
                    for k in ("depth", "region", "attached", "probe", "all")
                )
                if a.terms
                else ""
            ),
            flush=True,
        )
    if a.json:
        Path(a.json).write_text(json.dumps(res))
    for mode in ("linear", "back-and-forth", "spiral"):
        are = [o["ARE"] for o in res if o["rec"].startswith(mode)]
        ape = [o["APE"] for o in res if o["rec"].startswith(mode)]
        if are:
            print(
                f"{mode:15s} ARE mean {np.mean(are):.2f} median {np.median(are):.2f}   "
                f"APE mean {np.mean(ape):.2f} median {np.median(ape):.2f}  (n={len(are)})"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
