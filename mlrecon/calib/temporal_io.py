"""Signals for temporal calibration from PLUS sequences or MCAP recordings.

Fixed: a B-mode stream (line position, :func:`mlrecon.calib.temporal.line_position_signal`). Moving: a pose
stream (principal motion). Either may come from a PLUS sequence file or an MCAP recording.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mlrecon.calib.fcal import images_mf, relative_transform
from mlrecon.calib.temporal import line_position_signal
from mlrecon.errors import UserError
from mlrecon.io.mcap_io import read, read_raw
from mlrecon.io.plus_sequence import read_sequence
from mlrecon.runtime.messages import Image, Pose

DEFAULT_POSE_CHANNELS = ("/tracker/probe_to_reference", "/probe/pose/refined", "/probe/pose/tracked")


def is_mcap(path: str | Path) -> bool:
    """True for an MCAP file (by its magic bytes, falling back to the suffix)."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return f.read(8).startswith(b"\x89MCAP")
    except FileNotFoundError as e:
        raise UserError(f"{p}: no such file") from e
    except IsADirectoryError as e:
        raise UserError(f"{p} is a directory, expected a sequence file or recording") from e


def _channels(path: Path) -> list[str]:
    return sorted({topic for topic, _s, _t, _d in read_raw(path)})


def fixed_signal(
    path: str | Path, channel: str = "/us/image", clip: tuple[int, int, int, int] | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """Line-position signal ``(times s, rows px, frames read)`` of a B-mode sequence or recording."""
    p = Path(path)
    if is_mcap(p):
        imgs, times = [], []
        for _topic, t, payload in read(p, [channel]):
            if isinstance(payload, Image):
                data = payload.data if payload.data.ndim == 2 else payload.data[..., 0]
                imgs.append(data)
                times.append(t / 1e9)
        if not imgs:
            raise UserError(
                f"{p}: no Image messages on {channel}; channels: {', '.join(_channels(p)) or 'none'}"
            )
        ft, fv = line_position_signal(np.stack(imgs), np.array(times), clip)
        return ft, fv, len(imgs)
    seq = read_sequence(p)
    if seq.images.ndim != 3 or seq.images.shape[1] == 0:
        raise UserError(f"{p} holds no 2D image frames (shape {seq.images.shape}); --fixed needs the video")
    ok = seq.image_status
    frames = images_mf(seq)
    ft, fv = line_position_signal(frames[ok], seq.timestamps[ok], clip)
    return ft, fv, len(seq)


def moving_positions(
    path: str | Path, channel: str | None = None, transform: str = "ProbeToReference"
) -> tuple[np.ndarray, np.ndarray, str]:
    """Probe positions of a pose recording or tracker sequence: ``(times (m,) s, positions (m, 3), source)``.

    Only valid poses are returned. Positions are in the poses' unit (metres for MCAP, mm for PLUS);
    the lag search normalises the signals, so the unit does not matter.
    """
    p = Path(path)
    if is_mcap(p):
        chans = _channels(p)
        chosen = channel or next((c for c in DEFAULT_POSE_CHANNELS if c in chans), None)
        if chosen is None:
            raise UserError(
                f"{p}: none of {', '.join(DEFAULT_POSE_CHANNELS)} is present; name the pose channel with "
                f"--moving-channel (channels: {', '.join(chans) or 'none'})"
            )
        times, pos = [], []
        for _topic, t, payload in read(p, [chosen]):
            if isinstance(payload, Pose) and payload.valid:
                times.append(t / 1e9)
                pos.append(np.asarray(payload.T)[:3, 3])
        if len(times) < 4:
            raise UserError(
                f"{p}: channel {chosen} has {len(times)} valid Pose messages, at least 4 are needed"
            )
        return np.array(times), np.array(pos).reshape(-1, 3), chosen
    seq = read_sequence(p)
    frm, sep, to = transform.removesuffix("Transform").partition("To")
    if not sep:
        raise UserError(f"--moving-transform {transform!r} is not of the form <From>To<To>")
    m, ok = relative_transform(seq, frm, to)
    ts = seq.timestamps
    ok = ok & np.isfinite(ts)
    if ok.sum() < 4:
        raise UserError(f"{p}: {transform} is valid in only {int(ok.sum())} frames, at least 4 are needed")
    return ts[ok], m[ok, :3, 3], transform
