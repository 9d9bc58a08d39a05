"""Probe trackers: ``track.icg`` (default, CPU) and ``track.foundationpose`` (ONNX, user-supplied weights).

Both follow the same protocol with the divergence detector and the re-initialiser:

* every RGB-D frame gives a pose at the frame's log time on ``raw`` immediately (the detector reads it);
* the same poses are *held back* and released on ``tracked`` when the next divergence verdict covering
  them arrives (latency at most one check interval, about 0.33 s at 3 Hz): released as they are after a
  consistent check, released as missing after a divergence ("poses between the previous check and the
  divergence are marked missing", paper.md); the pose at the divergence itself is released once the
  re-initialised pose fed back from ``reinit.global`` arrives (that pose, or missing if the search failed);
* a pose older than ``max_hold_s`` is released as it is (so a graph without a detector still flows), and
  everything still held is released at the end of the stream;
* with ``backfill_s`` the missing poses of a gap (no pose, or marked missing by a divergence) are held
  with their frames for up to that long, and the next re-initialised pose fills them by tracking the
  frames backwards (``track.icg``; docs/tracking.md, "Backfill").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any

import numpy as np

from mlrecon.geometry.transforms import rotation_angle
from mlrecon.runtime.messages import CameraInfo, DivergenceCheck, Image, Pose, Scalar
from mlrecon.runtime.stage import (
    REQUIRED,
    InputPort,
    Out,
    OutputPort,
    Param,
    Stage,
    StageConfigError,
    register_stage,
)
from mlrecon.track.frame_check import blank_color
from mlrecon.track.icg import ICGConfig, ICGTracker
from mlrecon.track.probe_model import TimeBuffer, param_values, probe_mesh_from_context
from mlrecon.track.view_model import ViewModel, cached_view_model


def contour_refined_view_model(
    mesh: Any, cache_dir: Any, n_views: int, n_points: int, contour_image_size: int
) -> ViewModel:
    """The view model of ``mesh`` whose contour points come from renderings of ``contour_image_size``
    pixels (and its surface points from the default 240, cached like :func:`cached_view_model`).

    Both are drawn on the same Fibonacci lattice of ``n_views`` directions, so view ``i`` of one is view
    ``i`` of the other. The contour points of a 240-pixel rendering lie within about half a virtual pixel
    (0.4 mm) of the silhouette, and that error stays the same as long as the tracker picks the same view:
    on development linear seed 321 the region term's step at the true pose was +0.9 deg about the probe's
    axis from the model's contour alone (its own rendered silhouette as the colour evidence), +0.1 deg
    with 480 pixels. The surface points stay at 240: sampled at 480, more of them lie at grazing angles
    (the flatness test is per pixel), where the depth has holes."""
    vm = cached_view_model(mesh, cache_dir, n_views=n_views, n_surface=n_points, n_contour=n_points)
    if contour_image_size == 240:
        return vm
    vc = cached_view_model(
        mesh,
        cache_dir,
        n_views=n_views,
        n_surface=n_points,
        n_contour=n_points,
        image_size=contour_image_size,
    )
    return dataclasses.replace(
        vm, contour_points=vc.contour_points, contour_normals=vc.contour_normals, key=f"{vm.key}+{vc.key}"
    )


def _camera_ok(K: np.ndarray | None) -> bool:
    """Whether ``K`` (3, 3) is a usable camera model: finite, with positive focal lengths."""
    return K is not None and bool(np.all(np.isfinite(K))) and K[0, 0] > 0 and K[1, 1] > 0


def icg_config(pv: dict[str, Any]) -> ICGConfig:
    """The tracker's configuration from ``track.icg``'s parameter values ``pv`` (name -> value, as
    :func:`~mlrecon.runtime.stage.param_values` gives them)."""
    return ICGConfig(
        n_passes=int(pv["n_passes"]),
        n_iterations=int(pv["n_iterations"]),
        use_region=bool(pv["use_region"]),
        region_scales_px=tuple(
            min(float(x), float(pv["region_max_scale_px"])) for x in ICGConfig.region_scales_px
        ),
        region_robust_c=float(pv["region_robust_c"]),
        depth_sigma_m=float(pv["depth_sigma_m"]),
        occlusion_m=float(pv["occlusion_m"]),
        min_valid_fraction=float(pv["min_valid_fraction"]),
        min_support_fraction=float(pv["min_support_fraction"]),
        motion_filter=bool(pv["motion_filter"]),
        accel_sigma_rot=float(np.radians(pv["accel_sigma_rot_dps2"])),
        accel_sigma_trans=float(pv["accel_sigma_trans"]),
        manoeuvre_gate_m=float(pv["manoeuvre_gate_m"]),
        manoeuvre_accel_sigma_trans=float(pv["manoeuvre_accel_sigma_trans"]),
        data_information_scale=float(pv["data_information_scale"]),
        attached=bool(pv["attached_surface"]),
        attached_sigma_m=float(pv["attached_sigma_m"]),
        attached_settle_s=float(pv["attached_settle_s"]),
        attached_seed_votes=float(pv["attached_seed_votes"]),
        attached_half_life_s=float(pv["attached_half_life_s"]),
        attached_conflict_sigmas=float(pv["attached_conflict_sigmas"]),
        attached_conflict_frames=int(pv["attached_conflict_frames"]),
    )


class HeldPoses:
    """Poses held back until a divergence verdict covers them (see the module docstring).

    With ``backfill_ns`` > 0 the missing poses of a gap (the tracker had none, or a divergence marked them
    missing) are held up to that long, so that a re-initialised pose can fill them by tracking backwards
    (:meth:`reinit`); poses are always released in time order."""

    def __init__(self, max_hold_ns: int, backfill_ns: int = 0) -> None:
        self.max_hold_ns = max_hold_ns
        self.backfill_ns = backfill_ns
        self.pending: list[tuple[int, Pose, bool]] = []  # (log time, pose, in a gap)
        self.awaiting_reinit: int | None = None

    def add(self, t: int, pose: Pose, gap: bool = False) -> list[Out]:
        self.pending.append((t, pose, self.backfill_ns > 0 and gap and not pose.valid))
        # release what is too old (no verdict came)
        if self.awaiting_reinit is None:
            return self._release(lambda ti: ti <= t - self.max_hold_ns, None, now=t)
        return self._release_expired(t)

    def _release_expired(self, now: int) -> list[Out]:
        """Release only the gap poses older than the backfill window at log time ``now`` (in order)."""
        return self._release(lambda ti: False, None, now=now)

    def _release(self, cond: Any, as_missing: Any, now: int | None = None) -> list[Out]:
        """Release the pending poses from the oldest on while ``cond(t)`` holds; given ``now`` (a log
        time), gap poses are held for the backfill instead until they are older than its window.
        ``as_missing(t)`` marks them missing."""
        out = []
        while self.pending:
            ti, p, gap = self.pending[0]
            if gap and self.backfill_ns > 0 and now is not None:
                go = ti <= now - self.backfill_ns
            else:
                go = bool(cond(ti))
            if not go:
                break
            self.pending.pop(0)
            out.append(Out("tracked", ti, Pose.missing(p.frame_id) if as_missing and as_missing(ti) else p))
        return out

    def verdict(self, t: int, diverged: bool) -> list[Out]:
        """A check at ``t``: release t' < t as missing (diverged) or t' <= t as they are (consistent).
        With backfilling, a divergence marks t' < t missing and holds them for the re-initialisation."""
        if diverged:
            self.awaiting_reinit = t
            if self.backfill_ns > 0:
                self.pending = [
                    (ti, Pose.missing(p.frame_id) if ti < t else p, gap or ti < t)
                    for ti, p, gap in self.pending
                ]
                return self._release_expired(t)
            return self._release(lambda ti: ti < t, lambda ti: True)
        return self._release(lambda ti: ti <= t, None)

    def gap_before(self, t: int) -> list[int]:
        """Log times of the held gap poses just before ``t``, latest first (up to the first pose that is
        not one)."""
        times = []
        for ti, _p, gap in reversed(self.pending):
            if ti >= t:
                continue
            if not gap:
                break
            times.append(ti)
        return times

    def reinit(self, t: int, pose: Pose, filled: dict[int, Pose] | None = None) -> list[Out]:
        """The re-initialised pose for the divergence at ``t`` replaces the held pose at ``t``, and
        ``filled`` (log time -> pose, from tracking backwards) the held gap poses before it. A failed
        re-initialisation (``pose`` missing) with backfilling keeps the gap held."""
        filled = filled or {}
        failed = self.backfill_ns > 0 and not pose.valid
        self.pending = [
            (ti, pose, failed) if ti == t else (ti, filled.get(ti, p), gap and ti not in filled)
            for ti, p, gap in self.pending
        ]
        if not any(ti == t for ti, _, _ in self.pending):
            self.pending.append((t, pose, failed))
            self.pending.sort(key=lambda x: x[0])
        self.awaiting_reinit = None
        if failed:
            return self._release_expired(t)
        return self._release(lambda ti: ti <= t, None)

    def flush(self) -> list[Out]:
        return self._release(lambda ti: True, None)


class TrackerStage(Stage):
    """Shared frame pairing and the hold/verdict/reinit protocol of the trackers."""

    @property
    def pv(self) -> dict[str, Any]:
        return param_values(self)

    inputs = {
        "color": InputPort(Image, "RGB frames (rgb8)"),
        "depth": InputPort(Image, "depth frames (32FC1, metres), same log times as color"),
        "calibration": InputPort(CameraInfo, "camera intrinsics"),
        "reinit": InputPort(
            Pose, "re-initialised pose T_C_P from reinit.global", optional=True, feedback=True
        ),
        "divergence": InputPort(DivergenceCheck, "divergence verdicts", optional=True, feedback=True),
    }
    outputs = {
        "tracked": OutputPort(Pose, "T_C_P per frame, held until the covering divergence verdict"),
        "raw": OutputPort(Pose, "T_C_P per frame, immediately (for the divergence detector)"),
        "backfilled": OutputPort(
            Scalar,
            "at the log time of each pose on 'tracked' that was filled by tracking backwards: how long "
            "before the re-initialisation that filled it, s (such a pose had no divergence check)",
        ),
    }
    common_params = {
        "hold_for_checks": Param(bool, True, "hold poses until the divergence verdict covering them"),
        "max_hold_s": Param(float, 1.0, "release a held pose after this long without a verdict, s", min=0.0),
        "backfill_s": Param(
            float,
            10.0,
            "hold the missing poses of a gap this long, s, so that the next re-initialised pose fills them "
            "by tracking backwards (0: off; the gap's frames are kept: about 1.5 MB each at 640x480)",
            min=0.0,
        ),
        "backfill_live": Param(
            bool,
            False,
            "backfill in live and realtime modes too (the backward pass holds the tracker for about 13 ms a "
            "frame of the gap, so camera frames are dropped meanwhile)",
        ),
    }

    def setup(self) -> None:
        self.K: np.ndarray | None = None
        self.size: tuple[int, int] | None = None
        self.colors = TimeBuffer(8)
        self.depths = TimeBuffer(8)
        on = bool(self.pv["hold_for_checks"]) and (not self.context.live or bool(self.pv["backfill_live"]))
        self.backfill_ns = int(float(self.pv["backfill_s"]) * 1e9) if on else 0
        self.held = HeldPoses(int(self.pv["max_hold_s"] * 1e9), self.backfill_ns)
        self.gap_frames: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # held frames, depth as float16
        self.last_frame_t: int | None = None
        self.backfilled = 0  # poses filled by tracking backwards
        self.filled_by: dict[int, int] = {}  # log time of a filled pose -> that of its re-initialisation

    def backfill(
        self,
        T: np.ndarray,
        color: np.ndarray,
        depth: np.ndarray,
        frames: list[tuple[int, np.ndarray, np.ndarray]],
    ) -> dict[int, Pose]:
        """Poses for ``frames`` ((log time, colour, depth), latest first, all before the frame ``color`` /
        ``depth`` whose pose is ``T``), tracked backwards from ``T``: valid poses only, for the frames it
        reached; {} where the tracker cannot."""
        return {}

    def is_tracking(self) -> bool:
        """Whether the tracker has a pose to go on from (a gap otherwise)."""
        return True

    # subclasses implement these three
    def track_frame(self, t: int, color: np.ndarray, depth: np.ndarray) -> Pose:
        raise StageConfigError(f"{type(self).__name__} does not implement track_frame")

    def reset_to(self, T: np.ndarray, color: np.ndarray | None, depth: np.ndarray | None) -> None:
        pass

    def stop_tracking(self) -> None:
        pass

    def frame_extras(self, t: int) -> tuple[list[Out], bool]:
        """Extra outputs of the frame just tracked at ``t``, and whether its pose is too uncertain to be
        released on ``tracked`` (it still goes to ``raw``, for the detector)."""
        return [], False

    def _frame(self, t: int) -> list[Out]:
        c, d = self.colors.get(t), self.depths.get(t)
        if c is None or d is None or self.K is None:
            return []
        if self.last_frame_t is not None and t <= self.last_frame_t:
            return []
        self.last_frame_t = t
        assert isinstance(c, Image) and isinstance(d, Image)
        if blank_color(c.data):
            # a blank colour frame (camera fault): no pose, and the tracker keeps its state for the next
            pose = Pose.missing(c.frame_id or "camera")
        else:
            pose = self.track_frame(t, c.data, d.data)
        extras, uncertain = self.frame_extras(t)
        out = [Out("raw", t, pose), *extras]
        kept = Pose.missing(pose.frame_id) if uncertain and pose.valid else pose
        if self.pv["hold_for_checks"]:
            if self.backfill_ns > 0 and _camera_ok(self.K):
                # a frame without a usable camera model stays missing: the backward pass stops there
                self.gap_frames[t] = (c.data, np.asarray(d.data, np.float16))
            out += self._released(self.held.add(t, kept, gap=not self.is_tracking()))
        else:
            out.append(Out("tracked", t, kept))
        return out

    def _released(self, out: list[Out]) -> list[Out]:
        """``out``, after dropping the kept frames of the poses it releases and of all earlier ones, with a
        ``backfilled`` message beside each released pose that tracking backwards filled."""
        if self.gap_frames and out:
            last = max(o.log_time_ns for o in out)
            for k in [k for k in self.gap_frames if k <= last]:
                del self.gap_frames[k]
        if not self.filled_by:
            return out
        marked = []
        for o in out:
            marked.append(o)
            t_reinit = self.filled_by.pop(o.log_time_ns, None)
            if o.port == "tracked" and t_reinit is not None and o.payload.valid:
                dt = (t_reinit - o.log_time_ns) * 1e-9
                marked.append(Out("backfilled", o.log_time_ns, Scalar(dt, "s_before_reinit")))
        return marked

    def _fill(
        self, t: int, T: np.ndarray, color: np.ndarray | None, depth: np.ndarray | None
    ) -> dict[int, Pose]:
        """Backward poses for the held gap just before the re-initialisation at ``t``."""
        if self.backfill_ns <= 0 or color is None or depth is None or not _camera_ok(self.K):
            return {}
        frames = []
        for ti in self.held.gap_before(t):  # latest first, up to the first frame that was not kept
            if ti not in self.gap_frames:
                break
            frames.append((ti, *self.gap_frames[ti]))
        if not frames:
            return {}
        filled = self.backfill(T, color, depth, [(ti, c, np.asarray(d, np.float32)) for ti, c, d in frames])
        self.backfilled += len(filled)
        self.filled_by.update({ti: t for ti in filled})
        return filled

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        t = log_time_ns
        if port == "calibration":
            self.K = np.asarray(payload.K, float)
            self.size = (int(payload.width), int(payload.height))
            return []
        if port == "color":
            self.colors.put(t, payload)
            return self._frame(t)
        if port == "depth":
            self.depths.put(t, payload)
            return self._frame(t)
        if port == "divergence":
            if payload.diverged:
                self.stop_tracking()
            if not self.pv["hold_for_checks"]:
                return []
            return self._released(self.held.verdict(t, bool(payload.diverged)))
        if port == "reinit":
            filled: dict[int, Pose] = {}
            if payload.valid:
                c, d = self.colors.get(t), self.depths.get(t)
                color = c.data if isinstance(c, Image) else None
                depth = d.data if isinstance(d, Image) else None
                self.reset_to(np.asarray(payload.T, float), color, depth)
                filled = self._fill(t, np.asarray(payload.T, float), color, depth)
            return self._released(self.held.reinit(t, payload, filled)) if self.pv["hold_for_checks"] else []
        return []

    def finish(self) -> Iterable[Out]:
        if self.backfilled:
            self.context.log(
                f"stage {self.name!r}: {self.backfilled} missing poses filled by tracking backwards"
            )
        return self._released(self.held.flush())


@register_stage("track.icg")
class ICGTrackStage(TrackerStage):
    """Track the probe frame to frame with an ICG-style CPU tracker (sparse view models of the probe mesh,
    point-to-plane depth term, colour-histogram region term, damped Gauss-Newton on SE(3)). It starts and
    restarts from poses fed back by ``reinit.global``; see :mod:`mlrecon.stages.track` for the protocol."""

    params = {
        **TrackerStage.common_params,
        "n_views": Param(int, 500, "view-model viewpoints on the sphere", min=20),
        "n_points": Param(int, 200, "surface and contour points per view", min=20),
        "contour_image_size": Param(
            int,
            480,
            "side of the virtual image the view model's contour points are sampled from, pixels (the "
            "surface points come from the default 240): a contour point is only as exact as that image's "
            "pixel, and its error, the same for every frame that picks the view, turns the pose about the "
            "probe's axis",
            min=64,
        ),
        "n_passes": Param(int, 4, "correspondence passes per frame", min=1),
        "n_iterations": Param(int, 2, "Gauss-Newton iterations per pass", min=1),
        "use_region": Param(bool, True, "use the colour region term beside the depth term"),
        "region_max_scale_px": Param(
            float,
            2.0,
            "largest sample spacing of the region term's correspondence lines, pixels (the passes' spacings "
            "are 4, 2, 1, 1 px, capped at this): at 4 px a line of 17 samples spans 64 px, across the whole "
            "probe and the hand holding it, and one frame's coarse pass could turn a right pose by 8 degrees",
            min=0.5,
        ),
        "region_robust_c": Param(
            float,
            2.0,
            "Cauchy kernel width of the region term's lines, in each line's standard deviations (0: off): "
            "lines that latched onto the hand's outline beside the probe instead of the probe's edge no "
            "longer turn the pose",
            min=0.0,
        ),
        "depth_sigma_m": Param(float, 0.002, "depth measurement noise, metres", min=1e-5),
        "occlusion_m": Param(
            float, 0.01, "measurement this far in front of the model = occluder, m", min=0.0
        ),
        "min_valid_fraction": Param(
            float,
            0.3,
            "fraction of the checkable model points (a measurement under them, no occluder in front) with "
            "depth support to stay valid",
            min=0.0,
            max=1.0,
        ),
        "min_support_fraction": Param(
            float,
            0.08,
            "fraction of all model points of the view with depth support to stay valid (a probe covered "
            "completely, or out of view, is lost)",
            min=0.0,
            max=1.0,
        ),
        "motion_filter": Param(
            bool, True, "constant-velocity Kalman filter: the predicted pose is a prior of each frame"
        ),
        "accel_sigma_rot_dps2": Param(
            float, 1000.0, "motion filter: angular acceleration std of the hand, deg/s^2", min=1e-3
        ),
        "accel_sigma_trans": Param(
            float, 1.0, "motion filter: linear acceleration std of the hand, m/s^2", min=1e-6
        ),
        "manoeuvre_gate_m": Param(
            float,
            0.003,
            "motion filter: a frame whose pose lands farther than this from the prediction (metres) is "
            "tracked again with manoeuvre_accel_sigma_trans (0: never)",
            min=0.0,
        ),
        "manoeuvre_accel_sigma_trans": Param(
            float,
            5.0,
            "motion filter: linear acceleration std in a manoeuvre (a quick jerk turns at 10-20 m/s^2)",
            min=1e-6,
        ),
        "data_information_scale": Param(
            float, 1.0, "motion filter: factor on the data's Gauss-Newton information", min=1e-6
        ),
        "max_rotation_speed_dps": Param(
            float,
            360.0,
            "a frame whose pose turns faster than this (deg/s) from the last is rejected: missing pose, "
            "the tracker stays at the last pose (0 = no limit)",
            min=0.0,
        ),
        "speed_gate_after_frames": Param(
            int,
            5,
            "the rotation-speed gate applies from this many tracked frames after a re-initialisation on "
            "(its pose is a few degrees off, and the first frames turn it back faster than a hand turns)",
            min=0,
        ),
        "attached_surface": Param(
            bool,
            True,
            "learn the surface that moves with the probe (the hand holding it) while tracking well, and "
            "track it too",
        ),
        "attached_sigma_m": Param(
            float, 0.004, "depth noise assumed for the attached surface's points, metres", min=1e-5
        ),
        "attached_settle_s": Param(
            float, 0.0, "learn the attached surface only this long after a (re-)initialisation, s", min=0.0
        ),
        "attached_seed_votes": Param(
            float,
            8.0,
            "votes the attached surface gets from the frame of a (re-)initialisation, as if seen in that "
            "many frames (0: learn from later frames only)",
            min=0.0,
        ),
        "attached_half_life_s": Param(
            float,
            2.0,
            "the attached surface's memory: a voxel's weight halves over this many seconds of learning, s",
            min=1e-3,
        ),
        "attached_conflict_sigmas": Param(
            float,
            2.0,
            "forget the attached surface when, over attached_conflict_frames frames, the probe's own "
            "evidence points away from the pose by more than this many of its standard deviations on "
            "average (a hand learnt at a wrong re-initialisation); 0: never",
            min=0.0,
        ),
        "attached_conflict_frames": Param(int, 15, "frames averaged for attached_conflict_sigmas", min=1),
        "max_rotation_sigma_deg": Param(
            float,
            0.0,
            "a pose whose rotation the motion filter is less sure of than this (posterior std, deg) goes to "
            "raw but is released on tracked as missing (0 = release all)",
            min=0.0,
        ),
        "backfill_max_sigma_deg": Param(
            float,
            3.0,
            "the backward pass of a backfill stops where the motion filter's rotation std exceeds this, deg "
            "(the probe too hidden to pin the pose; no check covers the backward poses)",
            min=0.0,
        ),
    }

    outputs = {
        **TrackerStage.outputs,
        "uncertainty": OutputPort(
            Scalar, "posterior std of the pose's rotation about its least certain axis, degrees, per frame"
        ),
    }

    def setup(self) -> None:
        super().setup()
        mesh = probe_mesh_from_context(self.context)
        n = int(self.pv["n_points"])
        self.vm = contour_refined_view_model(
            mesh, self.context.cache_dir, int(self.pv["n_views"]), n, int(self.pv["contour_image_size"])
        )
        self.cfg = icg_config(self.pv)
        self.tracker: ICGTracker | None = None
        self.last_tracked_t: int | None = None
        self.rejected_steps = 0
        self.frames_since_reset = 0  # valid frames tracked since the last re-initialisation
        self.sigma_deg = float("nan")

    def _ensure(self) -> ICGTracker:
        assert self.K is not None
        if self.tracker is None or not np.array_equal(self.tracker.K, self.K):
            T = self.tracker.T if self.tracker is not None else None
            self.tracker = ICGTracker(self.vm, self.K, self.cfg)
            self.tracker.T = T
        return self.tracker

    def track_frame(self, t: int, color: np.ndarray, depth: np.ndarray) -> Pose:
        tr = self._ensure()
        self.sigma_deg = float("nan")
        if not tr.tracking:
            return Pose.missing()
        T_prev = None if tr.T is None else tr.T.copy()
        dt = 1.0 / 30.0
        if self.last_tracked_t is not None:
            dt = min(max((t - self.last_tracked_t) * 1e-9, 1e-3), 0.5)
        res = tr.track(color, depth, dt)
        self.sigma_deg = float(np.degrees(res.rotation_sigma))
        if not res.valid:
            return Pose.missing()
        frames_since_reset = self.frames_since_reset
        self.frames_since_reset += 1
        if T_prev is not None and self.last_tracked_t is not None:
            dt = max((t - self.last_tracked_t) * 1e-9, 1e-3)
            if self._turns_too_fast(T_prev, res.T, dt, frames_since_reset):
                tr.T = T_prev
                tr.forget_motion()
                self.rejected_steps += 1
                return Pose.missing()
        self.last_tracked_t = t
        return Pose(res.T)

    def _turns_too_fast(self, T_prev: np.ndarray, T: np.ndarray, dt: float, frames_since_reset: int) -> bool:
        """The rotation-speed gate: whether ``T`` turns from ``T_prev`` (both (4, 4)) faster than
        ``max_rotation_speed_dps`` over ``dt`` seconds, from the ``speed_gate_after_frames``-th frame after
        a reset on. A hand-held probe does not turn by tens of degrees between two frames: such a step is
        the tracker jumping (typically about the probe's weakly constrained long axis), not the probe."""
        max_speed = float(self.pv["max_rotation_speed_dps"])
        if max_speed <= 0 or frames_since_reset < int(self.pv["speed_gate_after_frames"]):
            return False
        return float(rotation_angle(T_prev[:3, :3].T @ T[:3, :3])) > np.radians(max_speed) * dt

    def frame_extras(self, t: int) -> tuple[list[Out], bool]:
        if not np.isfinite(self.sigma_deg):
            return [], False
        limit = float(self.pv["max_rotation_sigma_deg"])
        out = [Out("uncertainty", t, Scalar(self.sigma_deg, "rotation_sigma_deg"))]
        return out, limit > 0 and self.sigma_deg > limit

    def reset_to(self, T: np.ndarray, color: np.ndarray | None, depth: np.ndarray | None) -> None:
        if self.K is None:
            return
        self._ensure().reset(T, color, depth)
        self.last_tracked_t = None
        self.frames_since_reset = 0

    def stop_tracking(self) -> None:
        if self.tracker is not None:
            self.tracker.lose()

    def is_tracking(self) -> bool:
        return self.tracker is not None and self.tracker.tracking

    def backfill(
        self,
        T: np.ndarray,
        color: np.ndarray,
        depth: np.ndarray,
        frames: list[tuple[int, np.ndarray, np.ndarray]],
    ) -> dict[int, Pose]:
        """A second tracker, reset at the re-initialised pose on its frame, tracks ``frames`` backwards
        (latest first) until a frame's pose is not valid, its rotation std is over
        ``backfill_max_sigma_deg`` or it turns faster than ``max_rotation_speed_dps`` (after
        ``speed_gate_after_frames``)."""
        if self.K is None:
            return {}
        tr = ICGTracker(self.vm, self.K, self.cfg)
        tr.reset(T, color, depth)
        out: dict[int, Pose] = {}
        t_prev: int | None = None
        for k, (ti, c, d) in enumerate(frames):
            if blank_color(c) or tr.T is None:
                continue
            T_prev = tr.T.copy()
            dt = 1.0 / 30.0 if t_prev is None else min(max((t_prev - ti) * 1e-9, 1e-3), 0.5)
            res = tr.track(c, d, dt)
            if not res.valid or np.degrees(res.rotation_sigma) > float(self.pv["backfill_max_sigma_deg"]):
                # no divergence check covers a backward pose: where the probe is too hidden to pin the
                # pose (evaluation spiral 102: 11 % visible, the std rising past 3 deg), the backward
                # track drifts unseen (20 mm / 45 deg by the gap's first frame)
                break
            if self._turns_too_fast(T_prev, res.T, dt, k):
                break
            out[ti] = Pose(res.T)
            t_prev = ti
        return out


@register_stage("track.foundationpose")
class FoundationPoseTrackStage(TrackerStage):
    """Track the probe with FoundationPose render-and-compare (user-supplied refiner and scorer ONNX files,
    NGC ``input1``/``input2`` or ``render_input``/``transf_input`` naming), rendering with the CPU
    rasterizer. Without a pose it registers itself on the first frame that has a mask (42 views x 6 in-plane
    rotations, 5 refine passes, scorer); it also accepts poses fed back from ``reinit.global``. Tracking
    runs 2 refine passes per frame. Same hold / release protocol as ``track.icg``."""

    inputs = {
        **TrackerStage.inputs,
        "mask": InputPort(Image, "probe mask, for the registration of the first pose", optional=True),
    }
    params = {
        **TrackerStage.common_params,
        "refiner": Param(str, REQUIRED, "refiner ONNX (refine_model.onnx or refiner_hwc.onnx)", path=True),
        "scorer": Param(str, REQUIRED, "scorer ONNX (score_model.onnx or scorer_hwc.onnx)", path=True),
        "register_passes": Param(int, 5, "refine passes of the registration", min=1),
        "track_passes": Param(int, 2, "refine passes per tracked frame", min=1),
        "views_subdiv": Param(
            int, 1, "icosphere subdivisions of the registration views (1 = 42)", min=0, max=3
        ),
        "n_inplane": Param(int, 6, "in-plane rotations per registration view", min=1),
        "batch": Param(int, 64, "hypotheses per onnxruntime call", min=1),
        "max_jump_m": Param(float, 0.05, "a tracked step longer than this is reported lost, metres", min=0.0),
    }

    def setup(self) -> None:
        super().setup()
        from mlrecon.track.foundationpose import FoundationPose, FPConfig

        cfg = FPConfig(
            register_passes=int(self.pv["register_passes"]),
            track_passes=int(self.pv["track_passes"]),
            views_subdiv=int(self.pv["views_subdiv"]),
            n_inplane=int(self.pv["n_inplane"]),
            batch=int(self.pv["batch"]),
        )
        self.fp = FoundationPose(
            probe_mesh_from_context(self.context),
            self.context.resolve_path(self.pv["refiner"]),
            self.context.resolve_path(self.pv["scorer"]),
            cfg,
        )
        self.T: np.ndarray | None = None
        self.masks = TimeBuffer(8)

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        if port == "mask":
            self.masks.put(log_time_ns, payload)
            return self._frame(log_time_ns)  # a frame waiting for its mask to register
        return super().process(port, log_time_ns, payload)

    def track_frame(self, t: int, color: np.ndarray, depth: np.ndarray) -> Pose:
        assert self.K is not None
        if self.T is None:
            m = self.masks.get(t)
            if not isinstance(m, Image):
                return Pose.missing()
            self.T = self.fp.register(m.data, color, depth, self.K)
            return Pose(self.T) if self.T is not None else Pose.missing()
        T = self.fp.track(self.T, color, depth, self.K)
        if not np.all(np.isfinite(T)) or np.linalg.norm(T[:3, 3] - self.T[:3, 3]) > self.pv["max_jump_m"]:
            self.T = None
            return Pose.missing()
        self.T = T
        return Pose(T)

    def reset_to(self, T: np.ndarray, color: np.ndarray | None, depth: np.ndarray | None) -> None:
        self.T = np.asarray(T, float).copy()

    def stop_tracking(self) -> None:
        self.T = None
