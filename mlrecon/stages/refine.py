"""Pose refinement stages: the Pose Refiner (ONNX) and the classical baselines of the paper's Table 2.

All share one interface, so swapping them is one ``uses:`` line: input ``pose`` (Pose T_C_P, normally
/probe/pose/tracked), output ``pose`` (Pose T_C_P, normally /probe/pose/refined), one output per input at the
input's log time, and missing input poses (``valid`` false) stay missing in the output.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, ClassVar

import numpy as np

from mlrecon.refine.baselines import (
    ConstantVelocityKalman,
    KalmanParams,
    OneEuro,
    OneEuroParams,
    mean_filter,
    median_filter,
)
from mlrecon.runtime.messages import Pose
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage, StageConfigError, register_stage

_WINDOW_FILTERS: dict[str, Callable[[np.ndarray, np.ndarray, int], np.ndarray]] = {
    "mean": mean_filter,
    "median": median_filter,
}
_IN = {"pose": InputPort(Pose, "tracked probe pose T_C_P (valid false = missing)")}
_OUT = {"pose": OutputPort(Pose, "refined probe pose T_C_P, one per input, missing where the input is")}


def _params(stage: Stage) -> dict[str, Any]:
    """The validated params of ``stage`` (values, not the :class:`Param` schema the class declares)."""
    values: dict[str, Any] = stage.params
    return values


def _pose(T: np.ndarray | None, frame_id: str) -> Pose:
    return Pose.missing(frame_id) if T is None else Pose(np.asarray(T, float), frame_id, True)


@register_stage("refine.none")
class NoRefinement(Stage):
    """Pass the tracked poses through unchanged (the "raw" row of Table 2)."""

    inputs = _IN
    outputs = _OUT

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        return (Out("pose", log_time_ns, payload),)


class _CausalStage(Stage):
    """A causal per-frame filter (``self.filter.step(t, T | None)``), emitting each output immediately."""

    inputs = _IN
    outputs = _OUT
    filter: Any

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        pose: Pose = payload
        T = self.filter.step(log_time_ns * 1e-9, pose.T if pose.valid else None)
        return (Out("pose", log_time_ns, _pose(T, pose.frame_id)),)


@register_stage("refine.kalman")
class KalmanRefiner(_CausalStage):
    """Causal constant-velocity Kalman filter; rotation as an error-state filter on SO(3) (tangent-space
    innovation and correction), translation per axis. Missing frames: prediction only, output missing."""

    params = {
        "meas_pos_m": Param(float, KalmanParams.meas_pos_m, "measurement noise std of position, m", min=1e-9),
        "meas_rot_deg": Param(
            float,
            float(np.rad2deg(KalmanParams.meas_rot_rad)),
            "measurement noise std of rotation, degrees",
            min=1e-9,
        ),
        "accel_m_s2": Param(
            float, KalmanParams.accel_m_s2, "white-acceleration noise density, m/s^2/sqrt(Hz)", min=1e-9
        ),
        "ang_accel_rad_s2": Param(
            float,
            KalmanParams.ang_accel_rad_s2,
            "white angular-acceleration noise density, rad/s^2/sqrt(Hz)",
            min=1e-9,
        ),
    }

    def setup(self) -> None:
        p = _params(self)
        self.filter = ConstantVelocityKalman(
            KalmanParams(
                p["meas_pos_m"], float(np.deg2rad(p["meas_rot_deg"])), p["accel_m_s2"], p["ang_accel_rad_s2"]
            )
        )


@register_stage("refine.one_euro")
class OneEuroRefiner(_CausalStage):
    """Causal One Euro filter (speed-adaptive low-pass); translation per axis, rotation by a low-passed
    tangent-space step on SO(3). Missing frames: output missing, the filter state is kept."""

    params = {
        "min_cutoff_hz": Param(float, OneEuroParams.min_cutoff_hz, "cutoff at rest, Hz", min=1e-6),
        "beta_pos": Param(float, OneEuroParams.beta_pos, "cutoff increase per speed, Hz per m/s", min=0.0),
        "beta_rot": Param(
            float, OneEuroParams.beta_rot, "cutoff increase per angular speed, Hz per rad/s", min=0.0
        ),
        "d_cutoff_hz": Param(float, OneEuroParams.d_cutoff_hz, "cutoff of the speed estimate, Hz", min=1e-6),
    }

    def setup(self) -> None:
        p = _params(self)
        self.filter = OneEuro(
            OneEuroParams(p["min_cutoff_hz"], p["beta_pos"], p["beta_rot"], p["d_cutoff_hz"])
        )


class _WindowStage(Stage):
    """A centred moving-window filter: frame k is emitted when frame k + window // 2 has arrived (a latency
    of window // 2 frames); the last frames are emitted at end of stream with truncated windows."""

    inputs = _IN
    outputs = _OUT
    params = {
        "window": Param(int, 15, "odd window length, frames (latency window // 2 frames)", min=1, max=1001)
    }

    kind: ClassVar[str] = "median"

    def setup(self) -> None:
        window = _params(self)["window"]
        if window % 2 != 1:
            raise StageConfigError(f"stage {self.name!r}: window must be odd, got {window}")
        self.h = window // 2
        self.buf: list[tuple[int, Pose]] = []
        self.next = 0  # index into buf of the next frame to emit

    def _out(self, i: int) -> Out:
        t, pose = self.buf[i]
        if not pose.valid:
            return Out("pose", t, pose)
        lo, hi = max(0, i - self.h), min(len(self.buf), i + self.h + 1)
        T = np.stack([p.T for _, p in self.buf[lo:hi]])
        valid = np.array([p.valid for _, p in self.buf[lo:hi]])
        refined = _WINDOW_FILTERS[self.kind](T, valid, 2 * self.h + 1)
        return Out("pose", t, Pose(refined[i - lo], pose.frame_id, True))

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        self.buf.append((log_time_ns, payload))
        out = []
        while self.next + self.h < len(self.buf):
            out.append(self._out(self.next))
            self.next += 1
        drop = max(0, self.next - self.h)
        if drop:
            del self.buf[:drop]
            self.next -= drop
        return out

    def finish(self) -> Iterable[Out]:
        out = [self._out(i) for i in range(self.next, len(self.buf))]
        self.buf, self.next = [], 0
        return out


@register_stage("refine.mean")
class MeanRefiner(_WindowStage):
    """Centred moving mean: per-axis translation mean, chordal L2 mean of the rotations (projected onto
    SO(3)); missing frames are left out of the windows and stay missing."""

    kind = "mean"


@register_stage("refine.median")
class MedianRefiner(_WindowStage):
    """Centred moving median: per-axis translation median, chordal L1 median of the rotations (Weiszfeld);
    missing frames are left out of the windows and stay missing."""

    kind = "median"


@register_stage("refine.pose_refiner")
class PoseRefinerStage(Stage):
    """The dual-stage Pose Refiner (paper section 2) run by onnxruntime.

    ``mode: offline`` (default) collects the whole stream and refines it at end of stream (the paper's
    setting; the outputs then all come at the end, at their original log times). ``mode: online`` runs the
    network on a sliding window of ``window`` frames and emits each frame ``latency`` frames after it
    arrived. Missing poses are interpolated for the network input and stay missing; the sequence is split at
    gaps longer than ``max_gap`` frames.
    """

    inputs = _IN
    outputs = _OUT
    params = {
        "model": Param(
            str, "", "ONNX model; empty = the shipped mlrecon/models/pose_refiner.onnx", path=True
        ),
        "mode": Param(
            str,
            "offline",
            "offline (whole sequence at end of stream) or online (sliding window)",
            choices=("offline", "online"),
        ),
        "window": Param(int, 256, "online: window length, frames", min=2, max=100000),
        "latency": Param(int, 30, "online: frames between a pose's arrival and its refined output", min=0),
        "max_gap": Param(int, 30, "runs of more missing frames than this split the sequence", min=0),
        "output": Param(
            str,
            "stage2",
            "network output used: stage2 (full) or stage1 (ablation)",
            choices=("stage2", "stage1"),
        ),
        "threads": Param(int, 1, "onnxruntime intra-op threads", min=1, max=64),
    }

    def setup(self) -> None:
        from mlrecon.refine.inference import DEFAULT_MODEL, OnlineRefiner, OnnxRefiner

        p = _params(self)
        path = self.context.resolve_path(p["model"]) if p["model"] else DEFAULT_MODEL
        if not path.is_file():
            raise StageConfigError(f"stage {self.name!r}: model file {path} does not exist")
        try:
            self.refiner = OnnxRefiner(path, threads=p["threads"])
        except Exception as e:  # onnxruntime raises several types for unreadable models
            raise StageConfigError(
                f"stage {self.name!r}: cannot load {path} as a Pose Refiner model ({e})"
            ) from e
        if p["mode"] == "online":
            if p["latency"] >= p["window"]:
                raise StageConfigError(
                    f"stage {self.name!r}: latency ({p['latency']}) must be less than window ({p['window']})"
                )
            self.online: OnlineRefiner | None = OnlineRefiner(
                self.refiner, p["window"], p["latency"], p["max_gap"], p["output"]
            )
        else:
            self.online = None
        self.frames: list[tuple[int, Pose]] = []

    def _outs(self, items: list[tuple[Any, np.ndarray | None]]) -> list[Out]:
        return [Out("pose", t, _pose(T, fid)) for (t, fid), T in items]

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        pose: Pose = payload
        if self.online is not None:
            key = (log_time_ns, pose.frame_id)
            return self._outs(self.online.push(key, log_time_ns * 1e-9, pose.T if pose.valid else None))
        self.frames.append((log_time_ns, pose))
        return ()

    def finish(self) -> Iterable[Out]:
        from mlrecon.refine.inference import refine_sequence

        if self.online is not None:
            return self._outs(self.online.flush())
        if not self.frames:
            return ()
        t = np.array([ts for ts, _ in self.frames], float) * 1e-9
        T = np.stack([p.T for _, p in self.frames])
        valid = np.array([p.valid for _, p in self.frames])
        p = _params(self)
        R = refine_sequence(self.refiner, t, T, valid, p["max_gap"], output=p["output"])
        out = [
            Out("pose", ts, _pose(R[i] if pose.valid else None, pose.frame_id))
            for i, (ts, pose) in enumerate(self.frames)
        ]
        self.frames = []
        return out
