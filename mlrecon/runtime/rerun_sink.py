"""Log typed payloads to Rerun: every channel under its own entity path on the ``log_time`` timeline.

Mapping (channel ``/a/b`` -> entity ``a/b``):

=====================================  ===================================================================
payload                                Rerun
=====================================  ===================================================================
Image ``rgb8`` / ``bgr8`` / ``rgba8``  ``Image``
Image ``32FC1`` (metres)               ``DepthImage(meter=1.0)``; ``16UC1``/``mono16`` on a depth channel:
                                       ``DepthImage(meter=1000)`` (millimetres)
Image ``mono8`` on a mask / label      ``SegmentationImage`` (masks 0/255 get an annotation context)
channel (name has ``mask``/``label``)
Image ``mono8`` (B-mode)               ``Image``; the ultrasound channel is also drawn in 3D as a textured
                                       quad under the probe pose entity (``<pose>/us_plane``), placed by
                                       the image-to-probe calibration T_P_I and moved by the probe's
                                       motion over the calibration's lag_s (the frame was acquired at
                                       log time - lag_s)
CameraInfo                             ``Pinhole`` on the channel's parent entity (``/camera/calibration``
                                       -> ``camera``), so ``camera/color`` and ``camera/depth`` project
Pose (T_C_P)                           ``Transform3D`` (parent = camera = world root) + ``TransformAxes3D``,
                                       and the probe mesh (if given) as ``Mesh3D`` at ``<pose>/probe``;
                                       an invalid pose logs a flat ``Clear`` on it and on what is
                                       drawn under it (hidden)
Transform                              ``Transform3D``
Calibration                            ``Scalars`` of ``lag_s`` and ``error_m`` under the channel entity,
                                       matrix as ``TextDocument``; remembered for the ultrasound quad
DivergenceCheck                        ``Points3D`` of both centroids (``<entity>/centroids``) and
                                       ``Scalars`` of distance / threshold / diverged
StageStats                             ``Scalars`` per field under ``<entity>/<stage>/``
Scalar                                 ``Scalars``
Volume                                 downsampled ``Points3D`` of the non-zero voxels, grey by intensity
Text                                   ``TextLog``
=====================================  ===================================================================
"""

from __future__ import annotations

import bisect
import os
import shutil
import sys
import threading
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from mlrecon.errors import UserError
from mlrecon.geometry.transforms import interpolate_pose, invert, transform_points
from mlrecon.render.mesh import Mesh
from mlrecon.runtime import messages
from mlrecon.runtime.blueprint import default_blueprint

TIMELINE = "log_time"

_POSE_PRIORITY = ("refined", "tracked", "truth")
_HISTORY = 256  # poses kept per pose channel for the lag correction of the ultrasound quad
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4}
_SEGMENTATION_WORDS = ("mask", "label")


def entity_path(topic: str) -> str:
    """Entity path of a channel: the topic without its leading slash (``/a/b`` -> ``a/b``)."""
    path = topic.strip("/")
    return path or "root"


def pose_at(history: list[tuple[int, np.ndarray | None]], t_ns: int) -> np.ndarray | None:
    """Pose at ``t_ns`` interpolated (slerp + linear) between the two valid poses around it.

    Parameters
    ----------
    history : list of (int, ndarray or None)
        (log time ns, (4, 4) T_C_P or None for a missing pose), in time order.
    t_ns : int
        Query time, nanoseconds.

    Returns
    -------
    ndarray or None
        (4, 4) pose, or None if ``t_ns`` is outside the history or next to a missing pose.
    """
    times = [t for t, _ in history]
    i = bisect.bisect_right(times, t_ns)
    if i == 0 or i > len(history):
        return None
    t0, T0 = history[i - 1]
    if T0 is None:
        return None
    if t0 == t_ns or i == len(history):
        return T0 if t0 == t_ns else None
    t1, T1 = history[i]
    if T1 is None:
        return None
    return interpolate_pose(T0, T1, (t_ns - t0) / (t1 - t0))


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0].rstrip(".")


def _put_viewer_on_path() -> None:
    """Let ``spawn`` find the ``rerun`` viewer installed beside this Python (``.venv/bin``) when the
    virtual environment is not activated."""
    if shutil.which("rerun") is None:
        here = Path(sys.executable).parent
        if (here / "rerun").is_file():
            os.environ["PATH"] = f"{here}{os.pathsep}{os.environ.get('PATH', '')}"


def _pose_rank(topic: str) -> int:
    for i, word in enumerate(_POSE_PRIORITY):
        if word in topic:
            return i
    return len(_POSE_PRIORITY)


def us_plane_quad(image_to_probe: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Corners of an ultrasound image in the probe frame and their texture coordinates.

    Parameters
    ----------
    image_to_probe : ndarray
        (4, 4) T_P_I mapping pixel (u, v, 0, 1) to probe metres.
    width, height : int
        Image size in pixels; the quad spans the pixel edges (-0.5 .. W-0.5, -0.5 .. H-0.5).

    Returns
    -------
    positions : ndarray
        (4, 3) float32 corners in the probe frame, metres, order top-left, top-right, bottom-right,
        bottom-left (row 0 = transducer face).
    texcoords : ndarray
        (4, 2) float32 texture coordinates, (0, 0) = top-left pixel edge.
    """
    u0, u1, v0, v1 = -0.5, width - 0.5, -0.5, height - 0.5
    uv = np.array([[u0, v0, 0, 1], [u1, v0, 0, 1], [u1, v1, 0, 1], [u0, v1, 0, 1]], float)
    pts = (np.asarray(image_to_probe, float) @ uv.T).T[:, :3]
    tex = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    return pts.astype(np.float32), tex


def probe_mesh3d(mesh: Mesh) -> rr.Mesh3D:
    """A Rerun ``Mesh3D`` of a probe mesh (vertices in {P}, metres); face colours become vertex colours of
    unshared vertices so that every part keeps its own colour."""
    tri = mesh.vertices[mesh.faces].reshape(-1, 3).astype(np.float32)
    idx = np.arange(len(tri), dtype=np.uint32).reshape(-1, 3)
    colors = None
    if mesh.face_colors is not None:
        colors = np.repeat(mesh.face_colors, 3, axis=0)
    return rr.Mesh3D(vertex_positions=tri, triangle_indices=idx, vertex_colors=colors)


def volume_points(vol: messages.Volume, max_points: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    """Voxel centres and grey levels of a volume's non-zero voxels, strided down to at most ``max_points``.

    Parameters
    ----------
    vol : Volume
        (Z, Y, X) data with spacing (3,) x, y, z metres, origin (3,) and direction (3, 3).
    max_points : int
        Upper bound on the returned points (the voxel grid is strided evenly along all axes).

    Returns
    -------
    positions : ndarray
        (N, 3) float32 voxel centres in the volume's frame, metres.
    grey : ndarray
        (N,) uint8 intensities scaled to 0..255 over the volume's range.
    """
    data = np.asarray(vol.data)
    step = 1
    while np.count_nonzero(data[::step, ::step, ::step]) > max_points:
        step += 1
    sub = data[::step, ::step, ::step]
    z, y, x = np.nonzero(sub)
    ijk = np.stack([x, y, z], axis=1).astype(float) * step * np.asarray(vol.spacing, float)
    pos = ijk @ np.asarray(vol.direction, float).T + np.asarray(vol.origin, float)
    vals = sub[z, y, x].astype(np.float64)
    hi = float(vals.max()) if vals.size else 1.0
    grey = np.clip(255.0 * vals / (hi if hi > 0 else 1.0), 0, 255).astype(np.uint8)
    return pos.astype(np.float32), grey


class RerunSink:
    """Send channels to a Rerun viewer or an ``.rrd`` file.

    Parameters
    ----------
    spawn : bool
        Start a Rerun viewer and stream to it.
    rrd_path : path, optional
        Also (or instead) write everything to this ``.rrd`` file.
    application_id : str
        Rerun application id (the blueprint is stored per application).
    recording_id : str, optional
        Fixed recording id (default: a random one per process).
    us_topic : str
        Channel of the B-mode frames, drawn in 3D at the probe.
    blueprint : bool
        Send :func:`mlrecon.runtime.blueprint.default_blueprint`.
    probe_mesh : Mesh, optional
        The probe's mesh in {P}, metres: drawn under every pose entity (``<pose>/probe``) while that pose is
        valid, so the 3D view shows the probe itself, not only its axes.

    Notes
    -----
    With neither ``spawn`` nor ``rrd_path`` the data stays in Rerun's in-memory buffer (useful in tests).
    ``log`` never raises on payload content: a payload type it cannot show is counted in ``skipped``, a
    payload Rerun rejects (a malformed image) in ``failed`` with its last error.
    """

    def __init__(
        self,
        *,
        spawn: bool = False,
        rrd_path: str | Path | None = None,
        application_id: str = "mlrecon",
        recording_id: str | None = None,
        us_topic: str = "/us/image",
        blueprint: bool = True,
        probe_mesh: Mesh | None = None,
    ) -> None:
        self._probe_mesh = probe_mesh3d(probe_mesh) if probe_mesh is not None else None
        self._mesh_shown: dict[str, bool] = {}
        # entities drawn under each pose entity (the mesh, the US plane), cleared with it while it is missing
        self._pose_children: dict[str, set[str]] = {}
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        # Rerun's automatic "log_time" timeline is the wall clock of the log call; ours is the message time.
        self.rec.set_log_time_enabled(False)
        self._us_topic = us_topic
        bp = default_blueprint(us_topic=us_topic) if blueprint else None
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        if self.rrd_path is not None:
            if not self.rrd_path.parent.is_dir():
                raise UserError(f"{self.rrd_path}: folder {self.rrd_path.parent} does not exist")
            self.rec.save(self.rrd_path, default_blueprint=bp)
        if spawn:
            if sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            ):
                raise UserError(
                    "no display for a Rerun viewer (DISPLAY and WAYLAND_DISPLAY are unset); use --rrd FILE"
                )
            _put_viewer_on_path()
            try:
                self.rec.spawn(default_blueprint=bp)
            except Exception as e:  # rerun raises plain RuntimeError when no viewer binary can start
                raise UserError(
                    f"could not start the Rerun viewer ({_first_line(e)}); use --rrd FILE"
                ) from None
        self.rec.log("/", rr.ViewCoordinates.RDF, static=True)  # camera frame = world root, OpenCV axes
        self.counts: dict[str, int] = {}
        self.skipped: dict[str, int] = {}
        self.failed: dict[str, tuple[int, str]] = {}  # topic -> (count, last error)
        self._calib: tuple[int, np.ndarray, float] | None = None  # (source rank, T_P_I, lag_s)
        self._history: dict[str, deque[tuple[int, np.ndarray | None]]] = {}  # pose entity -> (t_ns, T_C_P)
        self._now = 0
        self._pose_entity: str | None = None
        self._pose_rank_seen = len(_POSE_PRIORITY) + 1
        self._pose_valid: dict[str, bool] = {}
        self._mask_context: set[str] = set()
        self._closed = False
        self._lock = threading.Lock()

    # -----------------------------------------------------------------------------------------------------
    def log(self, topic: str, log_time_ns: int, payload: Any) -> None:
        """Log one payload of ``topic`` at ``log_time_ns`` (nanoseconds on the ``log_time`` timeline).

        Thread-safe; Rerun's time cursor is per thread, so it is set on every call.
        """
        ent = entity_path(topic)
        handler = _HANDLERS.get(type(payload))
        with self._lock:
            if handler is None:
                self.skipped[topic] = self.skipped.get(topic, 0) + 1
                return
            self._now = int(log_time_ns)
            self.rec.set_time(TIMELINE, timestamp=np.datetime64(self._now, "ns"))
            try:
                handler(self, topic, ent, payload)
            except Exception as e:  # a malformed payload (wrong shape, NaN size) must not stop a run
                n, _ = self.failed.get(topic, (0, ""))
                self.failed[topic] = (n + 1, f"{type(e).__name__}: {e}")
                return
            self.counts[topic] = self.counts.get(topic, 0) + 1

    # -----------------------------------------------------------------------------------------------------
    def _image(self, topic: str, ent: str, p: messages.Image) -> None:
        enc, data = p.encoding, np.asarray(p.data)
        want = _CHANNELS.get(enc, 1)
        if not (data.ndim == 2 and want == 1 or data.ndim == 3 and data.shape[2] == want) or 0 in data.shape:
            raise ValueError(f"a {enc} image needs {want} channel(s), got shape {data.shape}")
        lowered = topic.lower()
        if enc == "32FC1":
            self.rec.log(ent, rr.DepthImage(data, meter=1.0))
        elif enc in ("16UC1", "mono16") and "depth" in lowered:
            self.rec.log(ent, rr.DepthImage(data, meter=1000.0))
        elif enc in ("mono8", "8UC1") and any(w in lowered for w in _SEGMENTATION_WORDS):
            if ent not in self._mask_context and "mask" in lowered:
                ctx = rr.AnnotationContext([(255, "probe", (255, 80, 0)), (1, "probe", (255, 80, 0))])
                self.rec.log(ent, ctx, static=True)
                self._mask_context.add(ent)
            self.rec.log(ent, rr.SegmentationImage(data, opacity=0.6))
        elif enc == "bgr8":
            self.rec.log(ent, rr.Image(data, color_model="BGR"))
        elif enc == "rgba8":
            self.rec.log(ent, rr.Image(data, color_model="RGBA"))
        elif enc == "rgb8":
            self.rec.log(ent, rr.Image(data, color_model="RGB"))
        else:
            self.rec.log(ent, rr.Image(data, color_model="L"))
        if topic == self._us_topic and data.ndim == 2:
            self._us_plane(data)

    def _us_plane(self, data: np.ndarray) -> None:
        if self._calib is None or self._pose_entity is None or not self._pose_valid.get(self._pose_entity):
            return
        h, w = data.shape
        pos, tex = us_plane_quad(self._calib[1], w, h)
        # The frame shows the probe at (log time - lag) while the pose entity shows it at log time: move the
        # quad by the probe's motion over the lag so that it sits where the frame was acquired.
        correction = self._lag_correction(self._pose_entity, self._now, self._calib[2])
        if correction is not None:
            pos = transform_points(correction, pos.astype(float)).astype(np.float32)
        grey = data if data.dtype == np.uint8 else np.clip(data, 0, 255).astype(np.uint8)
        self._pose_children.setdefault(self._pose_entity, set()).add(f"{self._pose_entity}/us_plane")
        self.rec.log(
            f"{self._pose_entity}/us_plane",
            rr.Mesh3D(
                vertex_positions=pos,
                triangle_indices=np.array([[0, 1, 2], [0, 2, 3]], np.uint32),
                vertex_texcoords=tex,
                albedo_texture=np.repeat(grey[:, :, None], 3, axis=2),
                face_rendering="DoubleSided",  # the plane is seen from both sides as the probe turns
            ),
        )

    def _lag_correction(self, ent: str, now_ns: int, lag_s: float) -> np.ndarray | None:
        """T_Pnow_Pacq: the probe at acquisition (now - lag) in the frame of the probe shown now, or None
        when the pose history does not bracket the acquisition time (then the quad is drawn uncorrected)."""
        if lag_s == 0.0 or not np.isfinite(lag_s):
            return None
        hist = [(t, T) for t, T in self._history.get(ent, ()) if t <= now_ns]
        if not hist or hist[-1][1] is None:
            return None
        T_now = hist[-1][1]
        T_acq = pose_at(hist, now_ns - int(round(lag_s * 1e9)))
        return None if T_acq is None else invert(T_now) @ T_acq

    def _caminfo(self, topic: str, ent: str, p: messages.CameraInfo) -> None:
        parent = ent.rsplit("/", 1)[0] if "/" in ent else ent
        self.rec.log(
            parent,
            rr.Pinhole(
                image_from_camera=np.asarray(p.K, float),
                resolution=[p.width, p.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.3,
            ),
        )

    def _pose(self, topic: str, ent: str, p: messages.Pose) -> None:
        rank = _pose_rank(topic)
        if rank < self._pose_rank_seen:
            self._pose_rank_seen, self._pose_entity = rank, ent
        hist = self._history.setdefault(ent, deque(maxlen=_HISTORY))
        hist.append((self._now, np.asarray(p.T, float) if p.valid else None))
        if not p.valid:
            self._pose_valid[ent] = False
            self._mesh_shown[ent] = False  # the clear hides the mesh too
            # one flat clear per entity (Rerun deprecates recursive clears)
            for path in (ent, *sorted(self._pose_children.get(ent, ()))):
                self.rec.log(path, rr.Clear(recursive=False))
            return
        self._pose_valid[ent] = True
        T = np.asarray(p.T, float)
        self.rec.log(ent, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), rr.TransformAxes3D(0.03))
        if self._probe_mesh is not None and not self._mesh_shown.get(ent):
            # logged again after each gap only: the child entity follows the pose's transform
            self._pose_children.setdefault(ent, set()).add(f"{ent}/probe")
            self.rec.log(f"{ent}/probe", self._probe_mesh)
            self._mesh_shown[ent] = True

    def _transform(self, topic: str, ent: str, p: messages.Transform) -> None:
        T = np.asarray(p.T, float)
        self.rec.log(ent, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), rr.TransformAxes3D(0.03))

    def _calibration(self, topic: str, ent: str, p: messages.Calibration) -> None:
        rank = 0 if topic.startswith("/calibration") else 1
        if self._calib is None or rank <= self._calib[0]:
            self._calib = (rank, np.asarray(p.image_to_probe, float), float(p.lag_s))
        self.rec.log(f"{ent}/lag_s", rr.Scalars([float(p.lag_s)]))
        if np.isfinite(p.error_m):
            self.rec.log(f"{ent}/error_m", rr.Scalars([float(p.error_m)]))
        matrix = "\n".join(" ".join(f"{v: .6g}" for v in row) for row in np.asarray(p.image_to_probe))
        self.rec.log(ent, rr.TextDocument(f"T_P_I ({p.source}):\n{matrix}\nlag_s = {p.lag_s}"))

    def _divergence(self, topic: str, ent: str, p: messages.DivergenceCheck) -> None:
        pts = [np.asarray(c, float) for c in (p.visual_centroid, p.tracked_centroid)]
        if all(c.shape == (3,) and np.all(np.isfinite(c)) for c in pts):
            colors = [(0, 200, 255), (255, 0, 0) if p.diverged else (0, 255, 0)]
            self.rec.log(
                f"{ent}/centroids",
                rr.Points3D(np.stack(pts), colors=colors, radii=0.004, labels=["visual", "tracked"]),
            )
        self.rec.log(f"{ent}/distance_m", rr.Scalars([float(p.distance_m)]))
        self.rec.log(f"{ent}/threshold_m", rr.Scalars([float(p.threshold_m)]))
        self.rec.log(f"{ent}/diverged", rr.Scalars([1.0 if p.diverged else 0.0]))

    def _stats(self, topic: str, ent: str, p: messages.StageStats) -> None:
        base = f"{ent}/{p.stage.strip('/') or 'stage'}"
        for field in ("messages_in", "messages_out", "drops", "latency_p50_s", "latency_p99_s", "errors"):
            self.rec.log(f"{base}/{field}", rr.Scalars([float(getattr(p, field))]))

    def _scalar(self, topic: str, ent: str, p: messages.Scalar) -> None:
        self.rec.log(ent, rr.Scalars([float(p.value)]))

    def _volume(self, topic: str, ent: str, p: messages.Volume) -> None:
        pos, grey = volume_points(p)
        self.rec.log(ent, rr.Points3D(pos, colors=np.repeat(grey[:, None], 3, axis=1), radii=0.0005))

    def _text(self, topic: str, ent: str, p: messages.Text) -> None:
        self.rec.log(ent, rr.TextLog(p.text))

    # -----------------------------------------------------------------------------------------------------
    def flush(self) -> None:
        """Push everything logged so far to the sinks."""
        try:
            self.rec.flush()
        except RuntimeError as e:
            raise UserError(
                f"the Rerun viewer did not take the data ({_first_line(e)}); use --rrd FILE"
            ) from None

    def close(self) -> None:
        """Flush and finalise the sinks (the ``.rrd`` footer is written here); idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.flush()
        except RuntimeError as e:  # a spawned viewer that died or never came up
            self.rec.disconnect()
            raise UserError(
                f"the Rerun viewer did not take the data ({_first_line(e)}); use --rrd FILE"
            ) from None
        self.rec.disconnect()

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_HANDLERS: dict[type, Any] = {
    messages.Image: RerunSink._image,
    messages.CameraInfo: RerunSink._caminfo,
    messages.Pose: RerunSink._pose,
    messages.Transform: RerunSink._transform,
    messages.Calibration: RerunSink._calibration,
    messages.DivergenceCheck: RerunSink._divergence,
    messages.StageStats: RerunSink._stats,
    messages.Scalar: RerunSink._scalar,
    messages.Volume: RerunSink._volume,
    messages.Text: RerunSink._text,
}
