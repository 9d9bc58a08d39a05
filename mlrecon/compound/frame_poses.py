"""Pose of each B-mode frame: lag shift and SE(3) interpolation between neighbouring pose samples.

Lag convention (DESIGN): a frame acquired at true time ``t`` carries log time ``t + lag_s``; its pose is the
probe pose at ``log_time - lag_s``. That time is bracketed by the two neighbouring pose samples; the pose is
interpolated between them (rotation by slerp, translation linearly, :func:`interpolate_pose`). A frame is
skipped, and counted, when

* a bracketing sample is a missing pose (``valid`` false), or the time lies outside the pose stream
  (``"missing"``);
* the two samples are more than ``max_gap_s`` apart (``"gap"``);
* the time lies less than ``settle_s`` after the tracker regained the pose, i.e. after the first valid
  sample that follows a missing pose (``"settling"``; a stream that starts valid has nothing to settle).
  A tracker that has just been re-initialised converges over a few frames (measured: 17 deg, then 11,
  4.5, 1.3 deg of rotation error in the frames after a re-initialisation), and a frame pasted with such
  a pose smears the structures it crosses.

A sample at exactly the frame time is used as it is.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mlrecon.geometry.transforms import interpolate_pose


@dataclasses.dataclass
class FramePoses:
    """Interpolated poses of frames.

    Attributes
    ----------
    T : ndarray
        (N, 4, 4) pose at each frame's acquisition time (identity where not ``ok``).
    ok : ndarray
        (N,) bool.
    missing, gap : int
        Frames skipped for a missing pose / too long a gap between samples.
    settling : int
        Frames skipped because they fall less than ``settle_s`` after the pose was (re)gained.
    """

    T: np.ndarray
    ok: np.ndarray
    missing: int
    gap: int
    settling: int = 0


def poses_at(
    frame_times_ns: np.ndarray,
    lag_s: float,
    pose_times_ns: np.ndarray,
    pose_T: np.ndarray,
    pose_valid: np.ndarray,
    *,
    max_gap_s: float = 0.1,
    settle_s: float = 0.0,
) -> FramePoses:
    """Interpolate the pose stream at every frame's acquisition time.

    Parameters
    ----------
    frame_times_ns : ndarray
        (N,) int64 frame log times, ns.
    lag_s : float
        Ultrasound lag behind the pose stream, seconds.
    pose_times_ns : ndarray
        (M,) int64 pose log times, ns, non-decreasing.
    pose_T : ndarray
        (M, 4, 4) poses.
    pose_valid : ndarray
        (M,) bool.
    max_gap_s : float
        Longest allowed time between the two bracketing samples, seconds.
    settle_s : float
        Skip frames less than this after the first valid sample following a missing pose, seconds (0:
        none).
    """
    ft = np.asarray(frame_times_ns, np.int64) - int(round(lag_s * 1e9))
    pt = np.asarray(pose_times_ns, np.int64)
    n = ft.size
    T = np.tile(np.eye(4), (n, 1, 1))
    ok = np.zeros(n, bool)
    if pt.size == 0:
        return FramePoses(T, ok, n, 0)
    valid = np.asarray(pose_valid, bool)
    # i1: first sample at or after t; i0: the one before (or the same sample when exactly equal).
    i1 = np.searchsorted(pt, ft, side="left")
    exact = (i1 < pt.size) & (pt[np.minimum(i1, pt.size - 1)] == ft)
    i0 = np.where(exact, i1, i1 - 1)
    inside = (i0 >= 0) & (i1 < pt.size)
    i0c, i1c = np.clip(i0, 0, pt.size - 1), np.clip(i1, 0, pt.size - 1)
    have = inside & valid[i0c] & valid[i1c]
    dt = (pt[i1c] - pt[i0c]).astype(np.float64) * 1e-9
    gap_bad = have & (dt > max_gap_s)
    use = have & ~gap_bad
    settling = np.zeros(n, bool)
    if settle_s > 0 and np.any(use):
        # time each sample's run of valid poses began (the first valid sample after an invalid one)
        start = valid & np.r_[False, ~valid[:-1]]
        began = np.where(start, pt, np.iinfo(np.int64).min)
        began = np.maximum.accumulate(began)
        b = began[i0c]
        lost_before = b > np.iinfo(np.int64).min
        settling = use & lost_before & (ft - np.where(lost_before, b, 0) < int(round(settle_s * 1e9)))
        use &= ~settling
    s = np.where(dt > 0, (ft - pt[i0c]).astype(np.float64) * 1e-9 / np.where(dt > 0, dt, 1.0), 0.0)
    if np.any(use):
        T[use] = interpolate_pose(pose_T[i0c[use]], pose_T[i1c[use]], s[use])
    ok[use] = True
    return FramePoses(T, ok, int(n - have.sum()), int(gap_bad.sum()), int(settling.sum()))
