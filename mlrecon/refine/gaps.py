"""Missing poses: fill short gaps for a filter's input and split a sequence at long gaps."""

from __future__ import annotations

import numpy as np

from mlrecon.geometry.transforms import interpolate_pose


def fill_missing(t: np.ndarray, T: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill missing poses by interpolation between the nearest valid neighbours.

    Rotation by slerp, translation linearly, at the missing frames' times; before the first and after the
    last valid pose the nearest valid pose is held.

    Parameters
    ----------
    t : ndarray
        (N,) frame times, s (any monotonic clock).
    T : ndarray
        (N, 4, 4) poses; entries at missing frames are ignored.
    valid : ndarray
        (N,) bool.

    Returns
    -------
    ndarray
        (N, 4, 4) poses, equal to ``T`` at valid frames.

    Raises
    ------
    ValueError
        If no pose is valid.
    """
    t = np.asarray(t, float)
    valid = np.asarray(valid, bool)
    out = np.array(T, float, copy=True)
    if valid.all():
        return out
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        raise ValueError("cannot fill missing poses: no pose in the sequence is valid")
    miss = np.flatnonzero(~valid)
    pos = np.searchsorted(idx, miss)
    i0 = idx[np.clip(pos - 1, 0, idx.size - 1)]
    i1 = idx[np.clip(pos, 0, idx.size - 1)]
    span = t[i1] - t[i0]
    s = np.where(span > 0, (t[miss] - t[i0]) / np.where(span > 0, span, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    out[miss] = interpolate_pose(out[i0], out[i1], s)
    return out


def split_segments(valid: np.ndarray, max_gap: int) -> list[tuple[int, int]]:
    """Split a sequence at runs of more than ``max_gap`` missing frames.

    Parameters
    ----------
    valid : ndarray
        (N,) bool.
    max_gap : int
        Longest run of missing frames that stays inside one segment (it is interpolated over).

    Returns
    -------
    list of (start, stop)
        Half-open index ranges, each starting and ending on a valid frame, in order.
    """
    valid = np.asarray(valid, bool)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) - 1 > max_gap)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    stops = np.concatenate([idx[breaks], [idx[-1]]]) + 1
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]
