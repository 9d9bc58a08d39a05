"""Calibration input from MCAP recordings (the simulator's or the pipeline's), as PLUS-like sequences.

:func:`sequence_from_recording` takes the B-mode frames of an image channel and, for each, the probe pose of
a Pose channel interpolated (slerp + linear) at the frame's acquisition time ``log_time - us_lag`` (the
MLRecon lag convention), converted to millimetres: a :class:`PlusSequence` with a ``<Probe>To<Reference>``
transform that :func:`mlrecon.calib.fcal.calibrate_spatial` can use directly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mlrecon.errors import UserError
from mlrecon.geometry.transforms import interpolate_pose
from mlrecon.io.mcap_io import read, read_metadata, read_raw
from mlrecon.io.plus_sequence import PlusSequence, format_matrix
from mlrecon.runtime.messages import Calibration, Image, Pose, Scalar

MM_PER_M = 1000.0


def poses_at(
    times_ns: np.ndarray, pose_t: np.ndarray, poses: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate ``(M, 4, 4)`` poses logged at ``pose_t`` (ns) at ``times_ns`` (invalid outside, at gaps).

    Returns
    -------
    T : np.ndarray
        ``(N, 4, 4)``.
    ok : np.ndarray
        ``(N,)`` bool: both bracketing poses valid (or an exact valid sample).
    """
    n = len(times_ns)
    out = np.tile(np.eye(4), (n, 1, 1))
    ok = np.zeros(n, bool)
    for i, t in enumerate(times_ns):
        k = int(np.searchsorted(pose_t, t, side="right"))
        if k > 0 and pose_t[k - 1] == t and valid[k - 1]:
            out[i], ok[i] = poses[k - 1], True
        elif 0 < k < len(pose_t) and valid[k - 1] and valid[k]:
            s = (t - pose_t[k - 1]) / (pose_t[k] - pose_t[k - 1])
            out[i], ok[i] = interpolate_pose(poses[k - 1], poses[k], s), True
    return out, ok


def recording_lag(path: Path) -> float | None:
    """The US lag in force in a recording (/calibration/us_lag or /calibration/image_to_probe), or None."""
    for _topic, _t, payload in read(path, ["/calibration/us_lag", "/calibration/image_to_probe"]):
        if isinstance(payload, Scalar):
            return float(payload.value)
        if isinstance(payload, Calibration):
            return float(payload.lag_s)
    return None


def sequence_from_recording(
    path: str | Path,
    image_channel: str = "/us/image",
    pose_channel: str = "/tracker/probe_to_reference",
    us_lag_s: float | None = None,
    transform_name: str = "ProbeToReference",
) -> tuple[PlusSequence, float]:
    """Frames and interpolated probe poses of a recording.

    Parameters
    ----------
    us_lag_s : float, optional
        US lag (s); by default the recording's /calibration/us_lag, else 0.

    Returns
    -------
    seq : PlusSequence
        ``(N, H, W)`` uint8 frames; fields ``<transform_name>Transform`` (mm), its status, Timestamp
        (log time, s).
    lag : float
        The lag used, seconds.

    Raises
    ------
    UserError
        If a channel is missing or holds the wrong type.
    """
    p = Path(path)
    lag = us_lag_s if us_lag_s is not None else recording_lag(p)
    lag = 0.0 if lag is None else float(lag)
    imgs, img_t, pose_t, poses, valid = [], [], [], [], []
    for topic, t, payload in read(p, [image_channel, pose_channel]):
        if topic == image_channel:
            if not isinstance(payload, Image):
                raise UserError(
                    f"{p}: channel {image_channel} carries {type(payload).__name__}, expected Image"
                )
            d = payload.data if payload.data.ndim == 2 else payload.data[..., 0]
            if d.dtype != np.uint8:
                raise UserError(f"{p}: channel {image_channel} is {payload.encoding}, expected 8-bit B-mode")
            imgs.append(d)
            img_t.append(t)
        else:
            if not isinstance(payload, Pose):
                raise UserError(
                    f"{p}: channel {pose_channel} carries {type(payload).__name__}, expected Pose"
                )
            pose_t.append(t)
            poses.append(np.asarray(payload.T, float))
            valid.append(bool(payload.valid))
    if not imgs or not poses:
        chans = sorted({topic for topic, _s, _t, _d in read_raw(p)})
        missing = image_channel if not imgs else pose_channel
        raise UserError(f"{p}: no messages on {missing}; channels present: {', '.join(chans) or 'none'}")
    shapes = {im.shape for im in imgs}
    if len(shapes) > 1:
        raise UserError(f"{p}: frames on {image_channel} change size ({sorted(shapes)})")
    t_img = np.array(img_t, np.int64)
    acq = t_img - int(round(lag * 1e9))
    T, ok = poses_at(acq, np.array(pose_t, np.int64), np.array(poses), np.array(valid))
    fields = []
    for i in range(len(imgs)):
        m = T[i].copy()
        m[:3, 3] *= MM_PER_M
        fields.append(
            {
                f"{transform_name}Transform": format_matrix(m),
                f"{transform_name}TransformStatus": "OK" if ok[i] else "INVALID",
                "Timestamp": f"{t_img[i] / 1e9:.9f}",
                "ImageStatus": "OK",
            }
        )
    header = {"UltrasoundImageOrientation": "MF", "ElementSpacing": "1 1 1"}
    scene = read_metadata(p).get("scene", {})
    if "us_width_m" in scene:
        header["MLReconImageWidthM"] = scene["us_width_m"]
    return PlusSequence(np.stack(imgs), fields, header, p, "mha"), lag


def spacing_from_header(seq: PlusSequence) -> float | None:
    """Approximate mm per pixel from a recording's image width in metres (simulator metadata), or None."""
    w = seq.header.get("MLReconImageWidthM")
    if w is None or seq.images.shape[2] == 0:
        return None
    try:
        return float(w) * MM_PER_M / seq.images.shape[2]
    except ValueError:
        return None
