"""PLUS sequence files <-> MCAP recordings.

Import (:func:`sequence_to_mcap`) writes, for every frame at log time ``Timestamp`` (ns):

* ``/us/image``: :class:`Image` with the frame's exact pixels (``mono8``; ``rgb8``/``rgba8``, ``mono16``,
  ``32FC1`` for other pixel types), frame_id ``"image"``. Tracker-only sequences have no image channel.
* one :class:`Pose` channel per transform, ``<From>To<To>`` -> ``/tracker/<from>_to_<to>`` (snake case), in
  METRES (the one mm -> m conversion), ``valid=False`` where the status is not OK, frame_id ``<to>``.
* ``/plus/frame_fields``: :class:`Text` holding the frame's fields as JSON, exactly as read (strings), so
  that export reproduces every field, transform digit and custom field.

and metadata records ``plus_header`` (the header fields) and ``plus_sequence`` (format, pixel type, frame
shape, field names). Export (:func:`mcap_to_sequence`) rebuilds the sequence from those; a recording
without ``/plus/frame_fields`` (a simulated one) is exported from its image and pose channels instead.
"""

from __future__ import annotations

import bisect
import json
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mlrecon.errors import UserError
from mlrecon.io.mcap_io import Recorder, read, read_metadata
from mlrecon.io.plus_sequence import PlusSequence, format_matrix
from mlrecon.runtime.messages import Calibration, Image, Pose, Scalar, Text

IMAGE_CHANNEL = "/us/image"
FIELDS_CHANNEL = "/plus/frame_fields"
CALIBRATION_CHANNEL = "/calibration/image_to_probe"
LAG_CHANNEL = "/calibration/us_lag"
MM_PER_M = 1000.0

_ENCODING_OF = {
    ("u1", 1): "mono8",
    ("u1", 3): "rgb8",
    ("u1", 4): "rgba8",
    ("u2", 1): "mono16",
    ("f4", 1): "32FC1",
}
_DTYPE_OF = {
    "mono8": "u1",
    "8UC1": "u1",
    "rgb8": "u1",
    "rgba8": "u1",
    "mono16": "u2",
    "16UC1": "u2",
    "32FC1": "f4",
}


def snake(name: str) -> str:
    """``"ProbeToTracker"`` -> ``"probe_to_tracker"``."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def pose_channel(transform_name: str) -> str:
    """Channel of a PLUS transform: ``"ProbeToTracker"`` -> ``"/tracker/probe_to_tracker"``."""
    return f"/tracker/{snake(transform_name)}"


def transform_to_frame(transform_name: str) -> str:
    """The ``To`` frame of ``"<From>To<To>"`` in lower case (``"tracker"``)."""
    m = re.match(r"^(.+?)To([A-Z].*)$", transform_name)
    return m.group(2).lower() if m else "reference"


def _encoding(seq: PlusSequence) -> str:
    imgs = seq.images
    ch = imgs.shape[3] if imgs.ndim == 4 else 1
    if imgs.ndim == 4 and seq.components <= 1:
        raise UserError(
            f"{seq.name}: frames of {imgs.shape[1:]} voxels (3D frames) cannot go on an image channel"
        )
    key = (imgs.dtype.str[1:], ch)
    if key not in _ENCODING_OF:
        raise UserError(
            f"{seq.name}: pixel type {imgs.dtype} with {ch} component(s) has no image encoding "
            "(supported: 8-bit 1/3/4 components, 16-bit unsigned, 32-bit float)"
        )
    return _ENCODING_OF[key]


def log_times_ns(seq: PlusSequence) -> np.ndarray:
    """``(N,)`` int64 log times from the frames' Timestamp (s); missing ones 1 ms after the previous frame."""
    ts = seq.timestamps
    out = np.zeros(len(ts), np.int64)
    prev = -1_000_000
    for i, t in enumerate(ts):
        v = int(round(t * 1e9)) if np.isfinite(t) and t >= 0 else prev + 1_000_000
        out[i] = max(v, 0)
        prev = out[i]
    return out


def sequence_to_mcap(
    seq: PlusSequence,
    out: str | Path,
    image_channel: str = IMAGE_CHANNEL,
    progress: Callable[[int, int], None] | None = None,
    calibration: Calibration | None = None,
) -> dict[str, object]:
    """Write ``seq`` as an MCAP recording; returns a summary (channels, counts).

    ``calibration`` (SI, e.g. from a PLUS config's Image -> Probe Transform) is written once on
    ``/calibration/image_to_probe`` at the first frame's time, and its lag on ``/calibration/us_lag``.
    """
    n = len(seq)
    has_images = seq.images.ndim >= 3 and seq.images.size > 0
    encoding = _encoding(seq) if has_images else ""
    names = seq.transform_names()
    mats = {}
    for name in names:
        m, ok = seq.transform(name)
        mats[name] = (m, ok)
    times = log_times_ns(seq)
    counts: dict[str, int] = {}
    with Recorder(out) as rec:
        rec.add_metadata("plus_header", seq.header)
        rec.add_metadata(
            "plus_sequence",
            {
                "file_format": seq.file_format,
                "source": str(seq.path or ""),
                "dtype": seq.images.dtype.str,
                "shape": json.dumps(list(seq.images.shape)),
                "components": str(seq.components),
                "field_names": json.dumps(seq.field_names()),
                "transforms": json.dumps({name: pose_channel(name) for name in names}),
                "image_channel": image_channel if has_images else "",
                "units": "poses in metres (PLUS mm / 1000); frame fields verbatim",
            },
        )
        if calibration is not None and n:
            t_first = int(times[0])
            rec.write(CALIBRATION_CHANNEL, t_first, calibration)
            rec.write(LAG_CHANNEL, t_first, Scalar(float(calibration.lag_s), "us_lag_s"))
            counts[CALIBRATION_CHANNEL] = counts[LAG_CHANNEL] = 1
        for i in range(n):
            if progress is not None:
                progress(i, n)
            t = int(times[i])
            if has_images:
                rec.write(image_channel, t, Image(seq.images[i], encoding, "image"))
            for name in names:
                m, ok = mats[name]
                if ok[i]:
                    T = _rigid_metres(m[i])
                    rec.write(pose_channel(name), t, Pose(T, transform_to_frame(name), True))
                else:
                    rec.write(pose_channel(name), t, Pose.missing(transform_to_frame(name)))
                counts[pose_channel(name)] = counts.get(pose_channel(name), 0) + 1
            rec.write(FIELDS_CHANNEL, t, Text(json.dumps(seq.frame_fields[i])))
    if has_images:
        counts[image_channel] = n
    counts[FIELDS_CHANNEL] = n
    return {"frames": n, "channels": counts, "image_encoding": encoding}


def _rigid_metres(m_mm: np.ndarray) -> np.ndarray:
    """Millimetre 4x4 -> metres, rotation orthonormalised (PLUS matrices are printed to ~6 digits)."""
    u, _, vt = np.linalg.svd(m_mm[:3, :3])
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    T = np.eye(4)
    T[:3, :3] = r
    T[:3, 3] = m_mm[:3, 3] / MM_PER_M
    return T


def mcap_to_sequence(
    path: str | Path,
    image_channel: str | None = None,
    pose_channels: dict[str, str] | None = None,
) -> PlusSequence:
    """Rebuild a PLUS sequence from a recording.

    Parameters
    ----------
    path : path
        MCAP recording (from :func:`sequence_to_mcap`, or any with an image channel).
    image_channel : str, optional
        Defaults to the imported one or ``/us/image``.
    pose_channels : dict, optional
        ``{transform name: channel}`` for recordings without ``/plus/frame_fields``; defaults to every
        ``/tracker/<a>_to_<b>`` Pose channel, named ``<A>To<B>``.

    Raises
    ------
    UserError
        If the recording has neither frame fields nor images, or a named channel is absent.
    """
    p = Path(path)
    meta = read_metadata(p)
    info = meta.get("plus_sequence", {})
    header = dict(meta.get("plus_header", {}))
    img_ch = image_channel or info.get("image_channel") or IMAGE_CHANNEL
    images: list[np.ndarray] = []
    image_times: list[int] = []
    fields: list[dict[str, str]] = []
    poses: dict[str, list[tuple[int, Pose]]] = {}
    for topic, t, payload in read(p):
        if topic == img_ch and isinstance(payload, Image):
            images.append(payload.data)
            image_times.append(t)
        elif topic == FIELDS_CHANNEL and isinstance(payload, Text):
            try:
                obj = json.loads(payload.text)
            except json.JSONDecodeError as e:
                raise UserError(f"{p}: a {FIELDS_CHANNEL} message at {t} ns is not JSON ({e.msg})") from e
            if not isinstance(obj, dict):
                raise UserError(f"{p}: a {FIELDS_CHANNEL} message at {t} ns is not a JSON object")
            fields.append({str(k): str(v) for k, v in obj.items()})
        elif isinstance(payload, Pose) and topic.startswith("/"):
            poses.setdefault(topic, []).append((t, payload))
    if info and fields:
        shape = json.loads(info.get("shape", "[0, 0, 0]"))
        dtype = np.dtype(info.get("dtype", "|u1"))
        if images:
            arr = np.stack(images).astype(dtype.newbyteorder("="), copy=False)
        else:
            arr = np.zeros([len(fields), *shape[1:]], dtype)
        if len(arr) != len(fields):
            raise UserError(f"{p}: {len(arr)} frames on {img_ch} but {len(fields)} on {FIELDS_CHANNEL}")
        return PlusSequence(arr, fields, header, p, info.get("file_format", "mha"))
    if not images:
        raise UserError(f"{p}: no Image messages on {img_ch} and no {FIELDS_CHANNEL} channel to export")
    arr = np.stack(images)
    if arr.dtype != np.uint8 and arr.dtype.str[1:] not in ("u2", "f4"):
        raise UserError(f"{p}: {img_ch} pixel type {arr.dtype} cannot be written to a PLUS sequence")
    chans = pose_channels
    if chans is None:
        chans = {}
        for topic in poses:
            m = re.match(r"^/tracker/([a-z0-9]+(?:_[a-z0-9]+)*)_to_([a-z0-9_]+)$", topic)
            if m:
                camel = "".join(w.capitalize() for w in m.group(1).split("_"))
                to = "".join(w.capitalize() for w in m.group(2).split("_"))
                chans[f"{camel}To{to}"] = topic
    for name, topic in chans.items():
        if topic not in poses:
            have = ", ".join(sorted(poses)) or "none"
            raise UserError(
                f"{p}: pose channel {topic} (for {name}) has no Pose messages; Pose channels: {have}"
            )
    fields = []
    for t in image_times:
        f: dict[str, str] = {}
        for name, topic in chans.items():
            pose = _pose_at(poses[topic], t)
            if pose is None:
                f[name + "Transform"] = format_matrix(np.eye(4))
                f[name + "TransformStatus"] = "INVALID"
            else:
                mm = np.array(pose.T, float)
                mm[:3, 3] *= MM_PER_M
                f[name + "Transform"] = format_matrix(mm)
                f[name + "TransformStatus"] = "OK" if pose.valid else "INVALID"
        f["Timestamp"] = f"{t / 1e9:.9f}"
        f["ImageStatus"] = "OK"
        fields.append(f)
    header.setdefault("UltrasoundImageOrientation", "MF")
    header.setdefault("ElementSpacing", "1 1 1")
    if arr.ndim == 4:
        header["ElementNumberOfChannels"] = str(arr.shape[3])
    return PlusSequence(arr, fields, header, p, "mha")


def _pose_at(samples: list[tuple[int, Pose]], t: int) -> Pose | None:
    """The pose logged at ``t``, else the latest before it (None if none precedes ``t``)."""
    k = bisect.bisect_right([ts for ts, _ in samples], t)
    return samples[k - 1][1] if k > 0 else None
