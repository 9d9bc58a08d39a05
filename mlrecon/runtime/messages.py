"""Message payload types and their protobuf encodings.

Stages exchange plain typed payloads (numpy arrays inside small dataclasses); the runtime encodes them to
protobuf only where they leave the process (MCAP recording, Rerun). Where a Foxglove schema exists it is used,
so that Foxglove and ``rerun file.mcap`` show images and poses as such; the project's own schemas (package
``mlrecon``) cover what Foxglove lacks: divergence checks, calibrations, volumes, runtime statistics.

Conventions (DESIGN.md): SI units, ``T_A_B`` maps points in frame B to frame A, 4x4 float64 matrices.
Depth images are ``32FC1`` in metres with 0 meaning "no measurement". A missing pose is written as a
``foxglove.PoseInFrame`` with an all-zero quaternion (Rerun and Foxglove treat it as invalid and hide it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration as PbCameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform as PbFrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame as PbPoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage as PbRawImage
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from mlrecon.geometry.transforms import matrix_to_quat_xyzw, quat_xyzw_to_matrix

# ---------------------------------------------------------------------------------------------------------
# Payload classes
# ---------------------------------------------------------------------------------------------------------

_DTYPE_OF_ENCODING = {
    "mono8": (np.uint8, 1),
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "rgba8": (np.uint8, 4),
    "mono16": (np.uint16, 1),
    "16UC1": (np.uint16, 1),
    "32FC1": (np.float32, 1),
    "8UC1": (np.uint8, 1),
}


@dataclasses.dataclass
class Image:
    """A raster image (``foxglove.RawImage``).

    Attributes
    ----------
    data : ndarray
        (H, W) or (H, W, C), dtype matching ``encoding``: ``rgb8`` (H, W, 3) uint8, ``mono8`` (H, W) uint8
        (B-mode, masks, label slices), ``32FC1`` (H, W) float32 (depth in metres, 0 = no measurement).
    encoding : str
        Foxglove / ROS encoding name.
    frame_id : str
        Frame of the image (``"camera"``, ``"image"``).
    """

    data: np.ndarray
    encoding: str = "mono8"
    frame_id: str = ""


@dataclasses.dataclass
class CameraInfo:
    """Pinhole intrinsics (``foxglove.CameraCalibration``).

    Attributes
    ----------
    K : ndarray
        (3, 3) intrinsic matrix, pixels.
    width, height : int
        Image size, pixels.
    D : ndarray
        Distortion coefficients (``plumb_bob``), empty for none.
    frame_id : str
    """

    K: np.ndarray
    width: int
    height: int
    D: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    frame_id: str = "camera"


@dataclasses.dataclass
class Pose:
    """A rigid pose ``T_frame_child`` (``foxglove.PoseInFrame``), for example T_C_P on /probe/pose/tracked.

    Attributes
    ----------
    T : ndarray
        (4, 4) float64 rigid transform, metres. Ignored when ``valid`` is false.
    frame_id : str
        The parent frame (``"camera"``).
    valid : bool
        False marks a missing pose (lost track, out of view, gap before a re-initialisation).
    """

    T: np.ndarray
    frame_id: str = "camera"
    valid: bool = True

    @staticmethod
    def missing(frame_id: str = "camera") -> Pose:
        return Pose(np.eye(4), frame_id, False)


@dataclasses.dataclass
class Transform:
    """A named rigid transform ``T_parent_child`` (``foxglove.FrameTransform``)."""

    T: np.ndarray
    parent: str
    child: str


@dataclasses.dataclass
class Calibration:
    """Image-to-probe calibration and stream lag (schema ``mlrecon.Calibration``).

    Attributes
    ----------
    image_to_probe : ndarray
        (4, 4) T_P_I mapping image pixel coordinates (u, v, 0, 1) to probe coordinates in metres; so it
        includes the pixel spacing and is not rigid.
    lag_s : float
        Ultrasound stream lag behind the pose stream, seconds (PLUS's TrackerLagSec sign convention is
        converted at the PLUS boundary).
    error_m : float
        Reported calibration error (3D reprojection), metres; NaN if unknown.
    source : str
        Where it came from (file, method).
    """

    image_to_probe: np.ndarray
    lag_s: float = 0.0
    error_m: float = float("nan")
    source: str = ""


@dataclasses.dataclass
class DivergenceCheck:
    """One divergence check (schema ``mlrecon.DivergenceCheck``). Centroids in the camera frame, metres."""

    visual_centroid: np.ndarray
    tracked_centroid: np.ndarray
    distance_m: float
    threshold_m: float
    diverged: bool
    valid: bool = True
    reason: str = ""


@dataclasses.dataclass
class Volume:
    """A scalar volume (schema ``mlrecon.Volume``).

    Attributes
    ----------
    data : ndarray
        (Z, Y, X) uint8, uint16 or float32.
    spacing : ndarray
        (3,) voxel size along x, y, z, metres.
    origin : ndarray
        (3,) position of voxel (0, 0, 0)'s centre in the reference frame, metres.
    direction : ndarray
        (3, 3) direction cosines (columns are the x, y, z axes).
    frame_id : str
    """

    data: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    frame_id: str = "reference"


@dataclasses.dataclass
class StageStats:
    """Per-stage statistics (schema ``mlrecon.StageStats``); latencies in seconds of wall time."""

    stage: str
    messages_in: int
    messages_out: int
    drops: int
    latency_p50_s: float
    latency_p99_s: float
    errors: int = 0


@dataclasses.dataclass
class Scalar:
    """A named number (schema ``mlrecon.Scalar``), for metrics and per-stage numbers."""

    value: float
    name: str = ""


@dataclasses.dataclass
class Text:
    """A free-form text / JSON record (schema ``mlrecon.Text``), for metadata and event logs."""

    text: str


# ---------------------------------------------------------------------------------------------------------
# The project's own protobuf schemas, built at import without protoc
# ---------------------------------------------------------------------------------------------------------

_F = descriptor_pb2.FieldDescriptorProto
_OWN_FIELDS: dict[str, list[tuple[str, int, bool]]] = {
    # name -> [(field, type, repeated)]
    "Calibration": [
        ("timestamp_ns", _F.TYPE_INT64, False),
        ("image_to_probe", _F.TYPE_DOUBLE, True),
        ("lag_s", _F.TYPE_DOUBLE, False),
        ("error_m", _F.TYPE_DOUBLE, False),
        ("source", _F.TYPE_STRING, False),
    ],
    "DivergenceCheck": [
        ("timestamp_ns", _F.TYPE_INT64, False),
        ("visual_centroid", _F.TYPE_DOUBLE, True),
        ("tracked_centroid", _F.TYPE_DOUBLE, True),
        ("distance_m", _F.TYPE_DOUBLE, False),
        ("threshold_m", _F.TYPE_DOUBLE, False),
        ("diverged", _F.TYPE_BOOL, False),
        ("valid", _F.TYPE_BOOL, False),
        ("reason", _F.TYPE_STRING, False),
    ],
    "Volume": [
        ("timestamp_ns", _F.TYPE_INT64, False),
        ("frame_id", _F.TYPE_STRING, False),
        ("size", _F.TYPE_UINT32, True),
        ("spacing", _F.TYPE_DOUBLE, True),
        ("origin", _F.TYPE_DOUBLE, True),
        ("direction", _F.TYPE_DOUBLE, True),
        ("dtype", _F.TYPE_STRING, False),
        ("data", _F.TYPE_BYTES, False),
    ],
    "StageStats": [
        ("timestamp_ns", _F.TYPE_INT64, False),
        ("stage", _F.TYPE_STRING, False),
        ("messages_in", _F.TYPE_UINT64, False),
        ("messages_out", _F.TYPE_UINT64, False),
        ("drops", _F.TYPE_UINT64, False),
        ("latency_p50_s", _F.TYPE_DOUBLE, False),
        ("latency_p99_s", _F.TYPE_DOUBLE, False),
        ("errors", _F.TYPE_UINT64, False),
    ],
    "Scalar": [
        ("timestamp_ns", _F.TYPE_INT64, False),
        ("name", _F.TYPE_STRING, False),
        ("value", _F.TYPE_DOUBLE, False),
    ],
    "Text": [
        ("timestamp_ns", _F.TYPE_INT64, False),
        ("text", _F.TYPE_STRING, False),
    ],
}


def _build_own_classes() -> dict[str, Any]:
    fdp = descriptor_pb2.FileDescriptorProto(
        name="mlrecon/messages.proto", package="mlrecon", syntax="proto3"
    )
    for msg_name, fields in _OWN_FIELDS.items():
        m = fdp.message_type.add(name=msg_name)
        for number, (fname, ftype, repeated) in enumerate(fields, start=1):
            m.field.add(
                name=fname,
                number=number,
                type=ftype,
                label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL,
            )
    pool = descriptor_pool.DescriptorPool()
    fd = pool.Add(fdp)
    return {name: message_factory.GetMessageClass(fd.message_types_by_name[name]) for name in _OWN_FIELDS}


OWN_PROTO: dict[str, Any] = _build_own_classes()
PbCalibration = OWN_PROTO["Calibration"]
PbDivergenceCheck = OWN_PROTO["DivergenceCheck"]
PbVolume = OWN_PROTO["Volume"]
PbStageStats = OWN_PROTO["StageStats"]
PbScalar = OWN_PROTO["Scalar"]
PbText = OWN_PROTO["Text"]


# ---------------------------------------------------------------------------------------------------------
# Codecs: payload <-> protobuf message
# ---------------------------------------------------------------------------------------------------------


class DecodeError(ValueError):
    """A message's bytes do not decode to its declared schema (one sentence)."""


def _set_stamp(stamp: Any, t_ns: int) -> None:
    stamp.seconds, stamp.nanos = divmod(int(t_ns), 1_000_000_000)


def _enc_image(p: Image, t: int) -> Any:
    if p.encoding not in _DTYPE_OF_ENCODING:
        raise ValueError(f"unknown image encoding {p.encoding!r}")
    a = np.ascontiguousarray(p.data)
    m = PbRawImage(frame_id=p.frame_id, width=a.shape[1], height=a.shape[0], encoding=p.encoding)
    m.step = a.shape[1] * a.itemsize * (a.shape[2] if a.ndim == 3 else 1)
    m.data = a.tobytes()
    _set_stamp(m.timestamp, t)
    return m


def _dec_image(m: Any) -> Image:
    if m.encoding not in _DTYPE_OF_ENCODING:
        raise DecodeError(f"image encoding {m.encoding!r} is not one of {sorted(_DTYPE_OF_ENCODING)}")
    dtype, ch = _DTYPE_OF_ENCODING[m.encoding]
    itemsize = np.dtype(dtype).itemsize
    row = m.width * ch * itemsize
    step = m.step or row
    if step < row or len(m.data) < step * m.height:
        raise DecodeError(
            f"image of {m.width}x{m.height} {m.encoding} needs {step * m.height} bytes, has {len(m.data)}"
        )
    buf = np.frombuffer(m.data, dtype=np.uint8, count=step * m.height).reshape(m.height, step)[:, :row]
    a = (
        np.ascontiguousarray(buf)
        .view(dtype)
        .reshape((m.height, m.width, ch) if ch > 1 else (m.height, m.width))
    )
    return Image(a, m.encoding, m.frame_id)


def _enc_caminfo(p: CameraInfo, t: int) -> Any:
    m = PbCameraCalibration(frame_id=p.frame_id, width=int(p.width), height=int(p.height))
    m.distortion_model = "plumb_bob" if len(p.D) else ""
    m.D.extend(float(x) for x in np.ravel(p.D))
    m.K.extend(float(x) for x in np.ravel(p.K))
    m.R.extend([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    P = np.zeros((3, 4))
    P[:, :3] = p.K
    m.P.extend(float(x) for x in P.ravel())
    _set_stamp(m.timestamp, t)
    return m


def _dec_caminfo(m: Any) -> CameraInfo:
    if len(m.K) != 9:
        raise DecodeError(f"camera calibration K has {len(m.K)} values, expected 9")
    return CameraInfo(np.array(m.K, float).reshape(3, 3), m.width, m.height, np.array(m.D, float), m.frame_id)


def _enc_pose(p: Pose, t: int) -> Any:
    m = PbPoseInFrame(frame_id=p.frame_id)
    _set_stamp(m.timestamp, t)
    if p.valid:
        T = np.asarray(p.T, float)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in T[:3, 3])
        q = matrix_to_quat_xyzw(T[:3, :3])
        m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = (
            float(v) for v in q
        )
    else:
        m.pose.orientation.x = m.pose.orientation.y = m.pose.orientation.z = m.pose.orientation.w = 0.0
    return m


def _dec_pose(m: Any) -> Pose:
    o = m.pose.orientation
    q = np.array([o.x, o.y, o.z, o.w])
    t = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
    n = float(np.linalg.norm(q))
    # An all-zero quaternion marks a missing pose; a non-finite one cannot be a pose either.
    if not (np.isfinite(n) and n >= 1e-9 and np.all(np.isfinite(t))):
        return Pose.missing(m.frame_id)
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(q / n)
    T[:3, 3] = t
    return Pose(T, m.frame_id, True)


def _enc_transform(p: Transform, t: int) -> Any:
    m = PbFrameTransform(parent_frame_id=p.parent, child_frame_id=p.child)
    _set_stamp(m.timestamp, t)
    T = np.asarray(p.T, float)
    m.translation.x, m.translation.y, m.translation.z = (float(v) for v in T[:3, 3])
    q = matrix_to_quat_xyzw(T[:3, :3])
    m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = (float(v) for v in q)
    return m


def _dec_transform(m: Any) -> Transform:
    T = np.eye(4)
    r = m.rotation
    q = np.array([r.x, r.y, r.z, r.w])
    t = np.array([m.translation.x, m.translation.y, m.translation.z])
    n = float(np.linalg.norm(q))
    if not (np.isfinite(n) and np.all(np.isfinite(t))):
        raise DecodeError(f"frame transform {m.parent_frame_id!r} -> {m.child_frame_id!r} is not finite")
    # An unset (all-zero) rotation is the identity, as Foxglove reads it.
    T[:3, :3] = quat_xyzw_to_matrix(q / n) if n >= 1e-9 else np.eye(3)
    T[:3, 3] = (m.translation.x, m.translation.y, m.translation.z)
    return Transform(T, m.parent_frame_id, m.child_frame_id)


def _enc_calib(p: Calibration, t: int) -> Any:
    return PbCalibration(
        timestamp_ns=int(t),
        image_to_probe=[float(x) for x in np.ravel(p.image_to_probe)],
        lag_s=float(p.lag_s),
        error_m=float(p.error_m),
        source=p.source,
    )


def _dec_calib(m: Any) -> Calibration:
    if len(m.image_to_probe) != 16:
        raise DecodeError(f"calibration image_to_probe has {len(m.image_to_probe)} values, expected 16")
    return Calibration(np.array(m.image_to_probe, float).reshape(4, 4), m.lag_s, m.error_m, m.source)


def _enc_div(p: DivergenceCheck, t: int) -> Any:
    return PbDivergenceCheck(
        timestamp_ns=int(t),
        visual_centroid=[float(x) for x in np.ravel(p.visual_centroid)],
        tracked_centroid=[float(x) for x in np.ravel(p.tracked_centroid)],
        distance_m=float(p.distance_m),
        threshold_m=float(p.threshold_m),
        diverged=bool(p.diverged),
        valid=bool(p.valid),
        reason=p.reason,
    )


def _dec_div(m: Any) -> DivergenceCheck:
    return DivergenceCheck(
        np.array(m.visual_centroid, float),
        np.array(m.tracked_centroid, float),
        m.distance_m,
        m.threshold_m,
        m.diverged,
        m.valid,
        m.reason,
    )


_VOLUME_DTYPES = ("uint8", "uint16", "float32", "int16", "uint32")


def _enc_volume(p: Volume, t: int) -> Any:
    a = np.ascontiguousarray(p.data)
    if a.ndim != 3 or str(a.dtype) not in _VOLUME_DTYPES:
        raise ValueError(f"volume must be 3-D of {_VOLUME_DTYPES}, got {a.shape} {a.dtype}")
    return PbVolume(
        timestamp_ns=int(t),
        frame_id=p.frame_id,
        size=[a.shape[2], a.shape[1], a.shape[0]],
        spacing=[float(x) for x in p.spacing],
        origin=[float(x) for x in p.origin],
        direction=[float(x) for x in np.ravel(p.direction)],
        dtype=str(a.dtype),
        data=a.tobytes(),
    )


def _dec_volume(m: Any) -> Volume:
    if m.dtype not in _VOLUME_DTYPES or len(m.size) != 3:
        raise DecodeError(
            f"volume has dtype {m.dtype!r} and {len(m.size)} sizes, expected one of {_VOLUME_DTYPES} and 3"
        )
    nx, ny, nz = m.size
    need = nx * ny * nz * np.dtype(m.dtype).itemsize
    if len(m.data) != need:
        raise DecodeError(f"volume of {nx}x{ny}x{nz} {m.dtype} needs {need} bytes, has {len(m.data)}")
    a = np.frombuffer(m.data, dtype=m.dtype).reshape(nz, ny, nx).copy()
    d = np.array(m.direction, float).reshape(3, 3) if len(m.direction) == 9 else np.eye(3)
    return Volume(a, np.array(m.spacing, float), np.array(m.origin, float), d, m.frame_id)


def _enc_stats(p: StageStats, t: int) -> Any:
    return PbStageStats(
        timestamp_ns=int(t),
        stage=p.stage,
        messages_in=p.messages_in,
        messages_out=p.messages_out,
        drops=p.drops,
        latency_p50_s=p.latency_p50_s,
        latency_p99_s=p.latency_p99_s,
        errors=p.errors,
    )


def _dec_stats(m: Any) -> StageStats:
    return StageStats(
        m.stage, m.messages_in, m.messages_out, m.drops, m.latency_p50_s, m.latency_p99_s, m.errors
    )


@dataclasses.dataclass(frozen=True)
class Codec:
    """How one payload class maps to one protobuf schema."""

    payload: type
    proto: Any
    encode: Callable[[Any, int], Any]
    decode: Callable[[Any], Any]

    @property
    def schema_name(self) -> str:
        return str(self.proto.DESCRIPTOR.full_name)


CODECS: tuple[Codec, ...] = (
    Codec(Image, PbRawImage, _enc_image, _dec_image),
    Codec(CameraInfo, PbCameraCalibration, _enc_caminfo, _dec_caminfo),
    Codec(Pose, PbPoseInFrame, _enc_pose, _dec_pose),
    Codec(Transform, PbFrameTransform, _enc_transform, _dec_transform),
    Codec(Calibration, PbCalibration, _enc_calib, _dec_calib),
    Codec(DivergenceCheck, PbDivergenceCheck, _enc_div, _dec_div),
    Codec(Volume, PbVolume, _enc_volume, _dec_volume),
    Codec(StageStats, PbStageStats, _enc_stats, _dec_stats),
    Codec(
        Scalar,
        PbScalar,
        lambda p, t: PbScalar(timestamp_ns=int(t), name=p.name, value=float(p.value)),
        lambda m: Scalar(m.value, m.name),
    ),
    Codec(Text, PbText, lambda p, t: PbText(timestamp_ns=int(t), text=p.text), lambda m: Text(m.text)),
)
BY_PAYLOAD: dict[type, Codec] = {c.payload: c for c in CODECS}
BY_SCHEMA: dict[str, Codec] = {c.schema_name: c for c in CODECS}


def schema_of(payload_type: type) -> str:
    """Protobuf schema name of a payload class, e.g. ``Image`` -> ``"foxglove.RawImage"``."""
    return BY_PAYLOAD[payload_type].schema_name


def encode(payload: Any, log_time_ns: int) -> tuple[str, bytes, Any]:
    """Encode a payload; returns (schema name, deterministic bytes, protobuf message)."""
    codec = BY_PAYLOAD.get(type(payload))
    if codec is None:
        raise TypeError(f"no schema for payload type {type(payload).__name__}")
    m = codec.encode(payload, log_time_ns)
    return codec.schema_name, m.SerializeToString(deterministic=True), m


def decode(schema_name: str, data: bytes) -> Any:
    """Decode bytes of a known schema to its payload; :class:`DecodeError` on bad bytes."""
    codec = BY_SCHEMA.get(schema_name)
    if codec is None:
        raise DecodeError(f"unknown schema {schema_name!r}; known: {', '.join(sorted(BY_SCHEMA))}")
    m = codec.proto()
    try:
        m.ParseFromString(data)
    except Exception as e:  # protobuf raises its own DecodeError with no useful type
        raise DecodeError(f"bytes do not parse as {schema_name}: {e}") from None
    return codec.decode(m)
