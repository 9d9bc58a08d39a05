"""Calibration stages: load a calibration, or compute one from a calibration recording.

* ``calibrate.static`` publishes a calibration file (MLRecon YAML or PLUS XML) once.
* ``calibrate.spatial`` collects B-mode frames and probe poses of an N-wire recording and publishes the
  ImageToProbe fitted at end of stream.
* ``calibrate.temporal`` collects B-mode frames of a moving flat reflector and probe poses and publishes
  the ultrasound stream's lag at end of stream.

All publish SI units: ``Calibration.image_to_probe`` maps pixels (u, v, 0, 1) to probe METRES.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from typing import Any

import numpy as np

from mlrecon.calib import spatial as sp
from mlrecon.calib.calibration_file import load_calibration, mm_to_m
from mlrecon.calib.nwire import NWireGeometry
from mlrecon.calib.pattern_match import match_pattern
from mlrecon.calib.recording_input import poses_at
from mlrecon.calib.temporal import lag_from_poses, line_position_signal
from mlrecon.calib.wire_segmentation import SegmentationParams, find_dots
from mlrecon.errors import UserError
from mlrecon.io.plus_config import read_config
from mlrecon.runtime.messages import Calibration, Image, Pose, Scalar
from mlrecon.runtime.stage import (
    ANY,
    InputPort,
    Out,
    OutputPort,
    Param,
    Stage,
    StageConfigError,
    register_stage,
)

MM_PER_M = 1000.0


@register_stage("calibrate.static")
class StaticCalibration(Stage):
    """Publish a calibration file's image-to-probe transform (pixels -> metres) and lag once.

    The file is MLRecon's calibration YAML or a PLUS configuration XML (its Image -> Probe Transform). It is
    published at the log time of the first message on ``trigger`` (wire the US image channel there), or at
    t = 0 at end of stream if nothing triggers it. ``lag_s`` overrides the file's lag when set.
    """

    inputs = {
        "trigger": InputPort(ANY, "any message; the calibration is published at its log time", optional=True)
    }
    outputs = {
        "calibration": OutputPort(Calibration, "image-to-probe T_P_I (pixels -> metres) and US lag"),
        "lag": OutputPort(Scalar, "US stream lag behind the pose stream, seconds"),
    }
    params = {
        "file": Param(str, doc="calibration YAML or PLUS config XML", path=True),
        "image_frame": Param(str, "Image", "PLUS image coordinate frame name"),
        "probe_frame": Param(str, "Probe", "PLUS probe coordinate frame name"),
        "lag_s": Param(float, float("nan"), "US lag override, seconds (NaN: take the file's)"),
    }

    def setup(self) -> None:
        path = self.context.resolve_path(self.config["file"])
        try:
            self.calibration = load_calibration(path, self.config["image_frame"], self.config["probe_frame"])
        except UserError as e:
            raise StageConfigError(f"stage {self.name!r}: {e}") from e
        if np.isfinite(self.config["lag_s"]):
            self.calibration.lag_s = float(self.config["lag_s"])
        self.sent = False

    def _emit(self, t: int) -> list[Out]:
        self.sent = True
        c = self.calibration
        return [Out("calibration", t, c), Out("lag", t, Scalar(float(c.lag_s), "us_lag_s"))]

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        return [] if self.sent else self._emit(log_time_ns)

    def finish(self) -> Iterable[Out]:
        return [] if self.sent else self._emit(0)


class _PoseBuffer:
    """Poses kept sorted by log time."""

    def __init__(self) -> None:
        self.times: list[int] = []
        self.poses: list[Pose] = []

    def add(self, t: int, pose: Pose) -> None:
        k = bisect.bisect_right(self.times, t)
        self.times.insert(k, t)
        self.poses.insert(k, pose)


@register_stage("calibrate.spatial")
class SpatialCalibrationStage(Stage):
    """N-wire spatial calibration of a recording: collect frames and probe poses, fit at end of stream.

    The phantom geometry, its registration (PhantomToReference) and the segmentation parameters come from a
    PLUS configuration; ``pose`` carries T_Reference_Probe in metres (e.g. /tracker/probe_to_reference).
    Every ``validation_every``-th segmented frame is held out to report the validation 3D reprojection
    error; the published calibration is fitted on the others (PLUS least squares, then the 3D wire-distance
    refinement). Frames without a pose within ``pose_tolerance_s`` or without the phantom are counted and
    reported through the runtime log.
    """

    inputs = {
        "image": InputPort(Image, "B-mode frames (mono8, MF orientation)"),
        "pose": InputPort(Pose, "T_Reference_Probe, metres"),
    }
    outputs = {"calibration": OutputPort(Calibration, "fitted T_P_I (pixels -> metres) with its error")}
    params = {
        "plus_config": Param(str, doc="PLUS config with PhantomDefinition and Phantom->Reference", path=True),
        "validation_every": Param(
            int, 4, "hold out every n-th segmented frame for validation (0: none)", min=0
        ),
        "pose_tolerance_s": Param(float, 0.05, "largest pose gap bridged for a frame, seconds", min=0.0),
        "us_lag_s": Param(float, 0.0, "US lag: a frame's pose is taken at log time - lag, seconds"),
        "refine": Param(bool, True, "apply the 3D wire-distance refinement after least squares"),
    }

    def setup(self) -> None:
        try:
            cfg = read_config(self.context.resolve_path(self.config["plus_config"]))
            self.geometry = NWireGeometry.from_phantom(cfg.require_phantom(), cfg.name)
            self.seg = SegmentationParams.from_config(cfg.segmentation, cfg.name)
            self.t_ref_phantom = cfg.transform("Phantom", "Reference")
        except UserError as e:
            raise StageConfigError(f"stage {self.name!r}: {e}") from e
        self.poses = _PoseBuffer()
        self.frames: list[tuple[int, np.ndarray]] = []
        self.last_t = 0

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        self.last_t = max(self.last_t, log_time_ns)
        if port == "pose":
            self.poses.add(log_time_ns, payload)
        elif isinstance(payload, Image):
            data = payload.data if payload.data.ndim == 2 else payload.data[..., 0]
            self.frames.append((log_time_ns, np.asarray(data, np.uint8)))
        return ()

    def finish(self) -> Iterable[Out]:
        tol = int(self.config["pose_tolerance_s"] * 1e9)
        skipped: dict[str, int] = {}
        dots, poses = [], []
        acq = np.array([t for t, _ in self.frames], np.int64) - int(round(self.config["us_lag_s"] * 1e9))
        pt = np.array(self.poses.times, np.int64)
        T_all, ok_all = poses_at(
            acq,
            pt,
            np.array([p.T for p in self.poses.poses]).reshape(-1, 4, 4),
            np.array([p.valid for p in self.poses.poses], bool),
        )
        for k, (_t, img) in enumerate(self.frames):
            j = int(np.searchsorted(pt, acq[k], side="right"))
            near = j > 0 and acq[k] - pt[j - 1] <= tol
            if not ok_all[k] or not near:
                skipped["no_pose"] = skipped.get("no_pose", 0) + 1
                continue
            m = match_pattern(find_dots(img, self.seg), self.geometry, self.seg)
            if m is None:
                skipped["no_pattern"] = skipped.get("no_pattern", 0) + 1
                continue
            t_ref_probe = np.array(T_all[k], float)
            t_ref_probe[:3, 3] *= MM_PER_M
            dots.append(m)
            poses.append(np.linalg.inv(t_ref_probe) @ self.t_ref_phantom)
        n = len(dots)
        every = self.config["validation_every"]
        is_val = np.zeros(n, bool)
        if every > 0:
            is_val[every - 1 :: every] = True
        d, p = np.array(dots).reshape(-1, self.geometry.n_patterns, 3, 2), np.array(poses).reshape(-1, 4, 4)
        if len(d) >= sp.MIN_FRAMES:
            flip_p, flip_w, _scores = sp.choose_labeling(self.geometry, d[~is_val], p[~is_val])
            d = sp.relabel(d, flip_p, flip_w)
        try:
            t_ref, t_lsq, _ = sp.fit_and_refine(self.geometry, d[~is_val], p[~is_val])
        except UserError as e:
            self.context.log(f"stage {self.name!r}: calibration failed: {e} (skipped frames: {skipped})")
            return ()
        t_pi = t_ref if self.config["refine"] else t_lsq
        vd, vp = (d[is_val], p[is_val]) if is_val.any() else (d, p)
        mid = sp.middle_points_probe(self.geometry, vd, vp)
        mean, _std, _mx = sp.plus_error_statistics(sp.reprojection_errors_3d(t_pi, vd[:, :, 1], mid))
        self.context.log(
            f"stage {self.name!r}: {n} of {len(self.frames)} frames segmented (skipped {skipped or 'none'}); "
            f"PRE3D {'validation' if is_val.any() else 'calibration'} mean {mean:.3f} mm"
        )
        cal = Calibration(mm_to_m(t_pi), 0.0, mean / MM_PER_M, "calibrate.spatial (N-wire)")
        return (Out("calibration", self.last_t, cal),)


@register_stage("calibrate.temporal")
class TemporalCalibrationStage(Stage):
    """Temporal calibration of a recording: lag of the B-mode stream behind the pose stream.

    Collects the B-mode frames of a flat reflector (water-tank bottom) and the probe poses of the same
    back-and-forth motion and, at end of stream, correlates the line position with the principal motion
    (coarse-to-fine, 1 ms). Publishes the US lag (MLRecon convention: a frame acquired at t is logged at
    t + lag) as a Scalar and as a Calibration carrying ``image_to_probe`` from ``spatial_file`` if given.
    """

    inputs = {
        "image": InputPort(Image, "B-mode frames of a flat reflector"),
        "pose": InputPort(Pose, "probe pose (any fixed parent frame), metres"),
    }
    outputs = {
        "lag": OutputPort(Scalar, "US stream lag behind the pose stream, seconds"),
        "calibration": OutputPort(Calibration, "spatial_file's image-to-probe with the measured lag"),
    }
    params = {
        "max_lag_s": Param(float, 2.0, "largest |lag| searched, seconds", min=0.001, max=60.0),
        "resolution_s": Param(float, 0.001, "fine search step, seconds", min=1e-5, max=0.1),
        "clip": Param(list, [], "line-search rectangle [x, y, w, h] in pixels; empty: whole frame"),
        "spatial_file": Param(
            str, "", "calibration file whose image-to-probe to publish with the lag", path=True
        ),
    }

    def setup(self) -> None:
        clip = self.config["clip"]
        if clip and (len(clip) != 4 or not all(isinstance(v, int) for v in clip)):
            raise StageConfigError(f"stage {self.name!r}: clip must be four whole numbers [x, y, w, h]")
        self.clip = tuple(clip) if clip else None
        self.spatial: Calibration | None = None
        if self.config["spatial_file"]:
            try:
                self.spatial = load_calibration(self.context.resolve_path(self.config["spatial_file"]))
            except UserError as e:
                raise StageConfigError(f"stage {self.name!r}: {e}") from e
        self.images: list[np.ndarray] = []
        self.image_t: list[float] = []
        self.pose_t: list[float] = []
        self.pos: list[np.ndarray] = []
        self.last_t = 0

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        self.last_t = max(self.last_t, log_time_ns)
        if port == "pose":
            if payload.valid:
                self.pose_t.append(log_time_ns / 1e9)
                self.pos.append(np.asarray(payload.T, float)[:3, 3])
        elif isinstance(payload, Image):
            self.images.append(payload.data if payload.data.ndim == 2 else payload.data[..., 0])
            self.image_t.append(log_time_ns / 1e9)
        return ()

    def finish(self) -> Iterable[Out]:
        if not self.images or len(self.pos) < 4:
            self.context.log(
                f"stage {self.name!r}: not enough frames ({len(self.images)}) or poses ({len(self.pos)})"
            )
            return ()
        ft, fv = line_position_signal(np.stack(self.images), np.array(self.image_t), self.clip)  # type: ignore[arg-type]
        mt, pos = np.array(self.pose_t), np.array(self.pos)
        try:
            r = lag_from_poses(ft, fv, mt, pos, self.config["max_lag_s"], self.config["resolution_s"])
        except UserError as e:
            self.context.log(f"stage {self.name!r}: temporal calibration failed: {e}")
            return ()
        us_lag = -r.lag_s
        self.context.log(f"stage {self.name!r}: US lag {us_lag:+.4f} s (correlation {r.correlation:.3f})")
        out = [Out("lag", self.last_t, Scalar(us_lag, "us_lag_s"))]
        if self.spatial is not None:
            cal = Calibration(self.spatial.image_to_probe, us_lag, self.spatial.error_m, "calibrate.temporal")
            out.append(Out("calibration", self.last_t, cal))
        return out


__all__ = ["StaticCalibration", "SpatialCalibrationStage", "TemporalCalibrationStage"]
