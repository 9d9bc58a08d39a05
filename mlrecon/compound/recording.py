"""Reconstruct an MCAP recording of our pipeline: /us/image frames posed by a probe-pose channel.

The reference frame is the camera {C}: each frame maps by ``T_C_I = T_C_P(t) @ T_P_I`` (pixel (u, v, 0, 1) to
camera metres), with ``T_C_P(t)`` interpolated at the frame's acquisition time (:mod:`frame_poses`) and
``T_P_I`` / the lag from the calibration channel in force.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mlrecon.compound.frame_poses import poses_at
from mlrecon.compound.grid import Grid, grid_from_frames
from mlrecon.compound.reconstruct import Reconstructor, Settings
from mlrecon.errors import UserError
from mlrecon.runtime.messages import Calibration, Image, Pose, Volume

POSE_CHANNELS = ("/probe/pose/refined", "/probe/pose/tracked", "/truth/probe_pose")
CALIBRATION_CHANNELS = ("/calibration/image_to_probe", "/truth/image_to_probe")


@dataclasses.dataclass
class RecordingInput:
    """Frames, poses and calibration read from a recording."""

    frames: np.ndarray  # (N, H, W)
    frame_times_ns: np.ndarray  # (N,)
    pose_channel: str
    pose_times_ns: np.ndarray  # (M,)
    pose_T: np.ndarray  # (M, 4, 4)
    pose_valid: np.ndarray  # (M,)
    calibration: Calibration
    calibration_channel: str


def read_recording(
    path: str | Path,
    *,
    image_channel: str = "/us/image",
    pose_channel: str | None = None,
    calibration_channel: str | None = None,
) -> RecordingInput:
    """Read what compounding needs from an MCAP recording.

    ``pose_channel`` None tries /probe/pose/refined, then /probe/pose/tracked, then /truth/probe_pose;
    ``calibration_channel`` None tries /calibration/image_to_probe then /truth/image_to_probe (the last
    calibration message in the file is used).
    """
    from mlrecon.io.mcap_io import read

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: recording not found")
    pose_cands = (pose_channel,) if pose_channel else POSE_CHANNELS
    cal_cands = (calibration_channel,) if calibration_channel else CALIBRATION_CHANNELS
    frames: list[np.ndarray] = []
    ftimes: list[int] = []
    poses: dict[str, list[tuple[int, Pose]]] = {c: [] for c in pose_cands}
    cals: dict[str, Calibration] = {}
    for topic, t, msg in read(p, [image_channel, *pose_cands, *cal_cands]):
        if topic == image_channel:
            if not isinstance(msg, Image) or msg.data.ndim != 2:
                raise UserError(f"{p}: {image_channel} must carry single-channel B-mode images (mono8)")
            if frames and msg.data.shape != frames[0].shape:
                raise UserError(
                    f"{p}: {image_channel} changes frame size from {frames[0].shape[::-1]} to "
                    f"{msg.data.shape[::-1]}"
                )
            frames.append(msg.data)
            ftimes.append(int(t))
        elif topic in poses and isinstance(msg, Pose):
            poses[topic].append((int(t), msg))
        elif isinstance(msg, Calibration):
            cals[topic] = msg
    if not frames:
        raise UserError(f"{p}: no frames on {image_channel}")
    chosen = next((c for c in pose_cands if poses.get(c)), None)
    if chosen is None:
        raise UserError(f"{p}: no pose messages on {', '.join(pose_cands)}; the frames have no pose")
    cal_ch = next((c for c in cal_cands if c in cals), None)
    if cal_ch is None:
        raise UserError(f"{p}: no calibration on {', '.join(cal_cands)}; image-to-probe is unknown")
    plist = sorted(poses[chosen], key=lambda x: x[0])
    return RecordingInput(
        frames=np.stack(frames),
        frame_times_ns=np.array(ftimes, np.int64),
        pose_channel=chosen,
        pose_times_ns=np.array([x[0] for x in plist], np.int64),
        pose_T=np.stack([np.asarray(x[1].T, float) for x in plist]),
        pose_valid=np.array([x[1].valid for x in plist], bool),
        calibration=cals[cal_ch],
        calibration_channel=cal_ch,
    )


@dataclasses.dataclass
class RecordingResult:
    volume: Volume
    coverage: np.ndarray
    frames_total: int
    frames_used: int
    skipped_missing: int
    skipped_gap: int
    pose_channel: str
    calibration_channel: str


def image_to_camera(
    rec: RecordingInput, max_gap_s: float, settle_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(N, 4, 4) T_C_I of every frame, (N,) ok, and the missing / gap skip counts (frames skipped while the
    pose settles, :func:`~mlrecon.compound.frame_poses.poses_at`, are counted as gap)."""
    fp = poses_at(
        rec.frame_times_ns,
        rec.calibration.lag_s,
        rec.pose_times_ns,
        rec.pose_T,
        rec.pose_valid,
        max_gap_s=max_gap_s,
        settle_s=settle_s,
    )
    T = np.einsum("nij,jk->nik", fp.T, np.asarray(rec.calibration.image_to_probe, float))
    return T, fp.ok, fp.missing, fp.gap + fp.settling


def reconstruct_recording(
    rec: RecordingInput,
    settings: Settings,
    *,
    spacing_m: float = 0.0005,
    max_gap_s: float = 0.1,
    settle_s: float = 0.0,
    max_extent_m: float = 1.0,
    backend: str = "numpy",
    grid: Grid | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> RecordingResult:
    """Compound a recording's frames in the camera frame (see module docstring)."""
    T, ok, missing, gap = image_to_camera(rec, max_gap_s, settle_s)
    if not np.any(ok):
        raise UserError(
            f"none of the {len(ok)} frames has a usable pose on {rec.pose_channel} "
            f"({missing} missing, {gap} with neighbouring poses more than {max_gap_s} s apart)"
        )
    h, w = rec.frames.shape[1:]
    if grid is None:
        grid = grid_from_frames(
            T[ok],
            w,
            h,
            np.full(3, spacing_m),
            clip_origin=_i2(settings.clip_origin),
            clip_size=_i2(settings.clip_size),
            max_extent=max_extent_m,
        )
    r = Reconstructor(grid, (h, w), settings, dtype=rec.frames.dtype, backend=backend)
    idx = np.flatnonzero(ok)
    for start in range(0, idx.size, 16):
        sel = idx[start : start + 16]
        r.add_frames(rec.frames[sel], T[sel])
        if progress is not None:
            progress(min(start + 16, idx.size), idx.size)
    data, cov = r.finish()
    vol = Volume(
        data=data,
        spacing=grid.spacing.copy(),
        origin=np.asarray(grid.origin, float).copy(),
        frame_id="camera",
    )
    return RecordingResult(
        vol, cov, len(ok), int(ok.sum()), missing, gap, rec.pose_channel, rec.calibration_channel
    )


def _i2(v: tuple[float, float] | None) -> tuple[int, int] | None:
    return None if v is None else (int(v[0]), int(v[1]))
