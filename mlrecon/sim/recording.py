"""Simulated recordings: every channel with its ground truth, as a deterministic message stream.

:class:`Simulation` turns a :class:`SimConfig` into a stream of ``(channel, log_time_ns, payload)`` in
log-time order (the ``source.sim`` stage and ``mlrecon simulate`` share it), plus the scene metadata and the
truth label volume. Every random choice comes from a ``numpy.random.SeedSequence(seed)`` split into
independent streams (scene, trajectory, faults, depth noise, colour noise, speckle, grip), so the same
config gives the same bytes.

Scenes:

* ``freehand``: RGB-D camera over a phantom (A, B, C) scanned in one of the modes, with faults.
* ``nwire``: the probe over an N-wire phantom in water, tracked (``/tracker/probe_to_reference``).
* ``water-tank``: the probe moved up and down over a flat tank bottom, tracked.

Lag convention: a B-mode frame acquired at time t is logged at t + lag_s (its pose is the probe pose at
log_time - lag_s).
"""

from __future__ import annotations

import dataclasses
import hashlib
import heapq
import json
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

import mlrecon
from mlrecon.errors import UserError
from mlrecon.geometry.transforms import make_T, so3_exp
from mlrecon.render.mesh import Mesh, face_width_of, load_probe_stl, make_linear_probe
from mlrecon.runtime.messages import Calibration, CameraInfo, Image, Pose, Scalar, Text, Volume
from mlrecon.sim.bmode import UltrasoundConfig, label_echo, synthesize, tissue_scatterers
from mlrecon.sim.camera import ColorNoiseModel, DepthNoiseModel, astra2_intrinsics, exposure_gains
from mlrecon.sim.hand import grip_flexion
from mlrecon.sim.nwire import NWirePhantom, load_phantom_definition, wire_distance, wire_intersections
from mlrecon.sim.phantom import BACKGROUND, PHANTOMS, REFLECTOR, WATER, Phantom, make_phantom
from mlrecon.sim.scene import FreehandScene
from mlrecon.sim.trajectory import FAULTS, MODES, FaultEvent, Trajectory, make_fault_schedule

SCENES = ("freehand", "nwire", "water-tank")
SIM_VERSION = "1"

# Channel -> payload type, for the stage's output ports and for documentation.
FREEHAND_CHANNELS: dict[str, type] = {
    "/camera/color": Image,
    "/camera/depth": Image,
    "/camera/calibration": CameraInfo,
    "/us/image": Image,
    "/truth/probe_pose": Pose,
    "/truth/us_probe_pose": Pose,
    "/truth/probe_mask": Image,
    "/truth/probe_visibility": Scalar,
    "/truth/faults": Text,
    "/truth/labels": Image,
    "/truth/image_to_probe": Calibration,
    "/truth/us_lag": Scalar,
    "/truth/phantom_pose": Pose,
    "/calibration/image_to_probe": Calibration,
    "/calibration/us_lag": Scalar,
}
TRACKED_CHANNELS: dict[str, type] = {
    "/us/image": Image,
    "/tracker/probe_to_reference": Pose,
    "/truth/us_probe_pose": Pose,
    "/truth/labels": Image,
    "/truth/image_to_probe": Calibration,
    "/truth/us_lag": Scalar,
    "/truth/phantom_pose": Pose,
    "/truth/nwire_points": Text,
}


def parse_resolution(text: str) -> tuple[int, int]:
    """``"640x480"`` -> (640, 480); UserError otherwise."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--resolution {text!r} is not WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise UserError(f"--resolution {text!r} must be between 16x16 and 4096x4096")
    return w, h


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """What to simulate (units: seconds, metres, Hz).

    Attributes
    ----------
    scene : {"freehand", "nwire", "water-tank"}
    mode : {"linear", "back-and-forth", "spiral", "free"}
        Scan mode of the freehand scene.
    phantom : {"A", "B", "C"}
    seconds : float
    seed : int
    width, height : int
        Camera resolution, pixels.
    camera_hz, us_hz : float
        Camera (and tracker) and B-mode frame rates.
    us_lag_s : float
        Ultrasound stream lag, seconds.
    faults : tuple of str
        Subset of ``occlusion``, ``out-of-view``, ``rapid``.
    probe_mesh : str or None
        STL file of the probe (mm), None for the generated default probe.
    probe_mesh_frame : {"auto", "as-is"}
        ``auto`` finds the probe frame from the shape (:func:`probe_frame_from_mesh`); ``as-is`` takes the
        STL as already in {P} (face centre at the origin, +z into the tissue).
    phantom_config : str or None
        PLUS XML with a PhantomDefinition for the N-wire scene (default fCal 2.0).
    label_spacing : float
        Voxel size of the truth label volume, metres.
    calibration_offset : bool
        Move the true image-to-probe slightly (up to 1 mm, 1 deg, seeded) away from the nominal geometry, so
        calibration has something to find.
    write_calibration : bool
        Also write the truth as the calibration in force (``/calibration/*``).
    """

    scene: str = "freehand"
    mode: str = "linear"
    phantom: str = "A"
    seconds: float = 10.0
    seed: int = 0
    width: int = 640
    height: int = 480
    camera_hz: float = 30.0
    us_hz: float = 20.0
    us_lag_s: float = 0.03
    faults: tuple[str, ...] = ()
    probe_mesh: str | None = None
    probe_mesh_frame: str = "auto"
    phantom_config: str | None = None
    label_spacing: float = 0.0005
    calibration_offset: bool = True
    write_calibration: bool = True

    def validate(self) -> None:
        """Raise UserError with one sentence on a bad field."""
        if self.scene not in SCENES:
            raise UserError(f"scene {self.scene!r} is not one of {', '.join(SCENES)}")
        if self.mode not in MODES:
            raise UserError(f"mode {self.mode!r} is not one of {', '.join(MODES)}")
        if self.phantom not in PHANTOMS:
            raise UserError(f"phantom {self.phantom!r} is not one of {', '.join(PHANTOMS)}")
        if not 0 < self.seconds <= 3600:
            raise UserError(f"seconds must be in (0, 3600], got {self.seconds}")
        for f in self.faults:
            if f not in FAULTS:
                raise UserError(f"fault {f!r} is not one of {', '.join(FAULTS)}")
        if not (0 < self.camera_hz <= 120 and 0 < self.us_hz <= 200):
            raise UserError(
                f"rates must be in (0, 120] Hz and (0, 200] Hz, got {self.camera_hz}, {self.us_hz}"
            )
        if not -1.0 < self.us_lag_s < 1.0:
            raise UserError(f"us lag must be within +-1 s, got {self.us_lag_s}")
        if self.probe_mesh_frame not in ("auto", "as-is"):
            raise UserError(f"probe mesh frame {self.probe_mesh_frame!r} is not 'auto' or 'as-is'")
        if not 1e-4 <= self.label_spacing <= 0.005:
            raise UserError(f"label spacing must be 0.1-5 mm (in metres), got {self.label_spacing}")


@dataclasses.dataclass
class ProbeSetup:
    """The probe: its mesh in {P}, B-mode geometry, true image-to-probe, and where the mesh came from."""

    mesh: Mesh
    us: UltrasoundConfig
    T_P_I: np.ndarray
    mesh_source: str
    mesh_sha256: str


def make_probe_setup(config: SimConfig, rng: np.random.Generator) -> ProbeSetup:
    """Load or generate the probe mesh, bring it into {P}, size the B-mode image to its face."""
    if config.probe_mesh:
        path = Path(config.probe_mesh)
        mesh = load_probe_stl(path, config.probe_mesh_frame)
        src = str(path)
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
    else:
        mesh = make_linear_probe()
        src = "generated:make_linear_probe"
        sha = mesh.sha256()
    # The array is at most 38 mm wide and fits within 90 % of the face's width.
    width = min(0.038, 0.9 * face_width_of(mesh))
    if width < 0.005:
        raise UserError(
            f"probe mesh {src}: its face is only {width * 1e3:.1f} mm wide; is it in metres or mm?"
        )
    columns = int(round(256 * width / 0.038))
    us = UltrasoundConfig(width_m=width, columns=max(columns, 32), frame_rate_hz=config.us_hz)
    T = us.image_to_probe()
    if config.calibration_offset:
        w = rng.normal(size=3)
        w *= np.deg2rad(rng.uniform(0.2, 1.0)) / np.linalg.norm(w)
        t = rng.normal(size=3)
        t *= rng.uniform(0.0002, 0.001) / np.linalg.norm(t)
        T = make_T(so3_exp(w), t) @ T
    return ProbeSetup(mesh, us, T, src, sha)


def _ns(t: float) -> int:
    return int(round(t * 1e9))


class Simulation:
    """A configured simulation: metadata, the message stream and the truth label volume.

    Parameters
    ----------
    config : SimConfig
    """

    def __init__(self, config: SimConfig) -> None:
        config.validate()
        self.config = config
        ss = np.random.SeedSequence(int(config.seed))
        names = ("probe", "scene", "trajectory", "faults", "depth", "color", "speckle", "grip", "phantom")
        self._rngs = {n: np.random.default_rng(s) for n, s in zip(names, ss.spawn(len(names)), strict=True)}
        self.probe = make_probe_setup(config, self._rngs["probe"])
        self._speckle_seed = int(self._rngs["speckle"].integers(2**63))
        self.faults: list[FaultEvent] = []
        self.phantom: Phantom | None = None
        self.nwire: NWirePhantom | None = None
        if config.scene == "freehand":
            self.phantom = make_phantom(config.phantom, int(self._rngs["phantom"].integers(2**31)))
            self.faults = make_fault_schedule(config.faults, config.seconds, self._rngs["faults"])
            self.K = astra2_intrinsics(config.width, config.height)
            self.scene = FreehandScene(
                self.phantom, self.probe.mesh, self.K, config.width, config.height, self._rngs["scene"]
            )
            self.trajectory = Trajectory(
                config.mode,
                config.seconds,
                self._rngs["trajectory"],
                self.phantom.surface,
                self.faults,
                out_of_view_offset=self._out_of_view_offset(self._rngs["faults"]),
            )
        elif config.scene == "nwire":
            self.nwire = load_phantom_definition(config.phantom_config)
        self.channels = FREEHAND_CHANNELS if config.scene == "freehand" else TRACKED_CHANNELS

    def _out_of_view_offset(self, rng: np.random.Generator) -> np.ndarray:
        """A lift-and-shift (in {Ph}) that takes the whole probe out of this camera's view."""
        scene = self.scene
        v = self.probe.mesh.vertices
        corners = np.array(
            [
                [x, y, z]
                for x in v[:, 0].take([v[:, 0].argmin(), v[:, 0].argmax()])
                for y in v[:, 1].take([v[:, 1].argmin(), v[:, 1].argmax()])
                for z in v[:, 2].take([v[:, 2].argmin(), v[:, 2].argmax()])
            ]
        )
        top = float(self.phantom.size[2]) if self.phantom is not None else 0.0
        start = rng.uniform(0, 2 * np.pi)
        best, best_margin = np.array([0.0, 0.4, 0.25]), -np.inf
        for mag in (0.4, 0.55, 0.7, 0.9):
            for k in range(8):
                a = start + k * np.pi / 4
                off = np.array([mag * np.cos(a), mag * np.sin(a), 0.25])
                # The probe upright (z down) at the excursion's height, in the camera frame.
                R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
                p_ph = corners @ R.T + np.array([0.0, 0.0, top]) + off
                p_c = p_ph @ scene.T_C_Ph[:3, :3].T + scene.T_C_Ph[:3, 3]
                if np.all(p_c[:, 2] <= 0.05):
                    return off
                front = p_c[p_c[:, 2] > 0.05]
                uv = front[:, :2] / front[:, 2:3] * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
                # Margin outside the image of the nearest corner, pixels (positive = outside).
                dx = np.maximum(-uv[:, 0], uv[:, 0] - (self.config.width - 1))
                dy = np.maximum(-uv[:, 1], uv[:, 1] - (self.config.height - 1))
                margin = float(np.min(np.maximum(dx, dy)))
                if margin > 0.1 * self.config.width:
                    return off
                if margin > best_margin:
                    best, best_margin = off, margin
        return best

    # ----------------------------------------------------------------------------------------------
    def metadata(self) -> dict[str, str]:
        """The ``scene`` metadata record (all values strings)."""
        c = self.config
        md = {
            "scene": c.scene,
            "mode": c.mode if c.scene == "freehand" else "",
            "phantom": c.phantom
            if c.scene == "freehand"
            else (self.nwire.name if self.nwire else "water tank"),
            "seed": str(c.seed),
            "seconds": repr(float(c.seconds)),
            "resolution": f"{c.width}x{c.height}",
            "camera_hz": repr(float(c.camera_hz)),
            "us_hz": repr(float(c.us_hz)),
            "us_lag_s": repr(float(c.us_lag_s)),
            "faults": ",".join(c.faults),
            "fault_events": json.dumps([dataclasses.asdict(e) for e in self.faults]),
            "probe_mesh": self.probe.mesh_source,
            "probe_mesh_sha256": self.probe.mesh_sha256,
            "probe_mesh_frame": c.probe_mesh_frame if c.probe_mesh else "generated",
            "us_width_m": repr(self.probe.us.width_m),
            "us_depth_m": repr(self.probe.us.depth_m),
            "image_to_probe": json.dumps(np.round(self.probe.T_P_I, 12).ravel().tolist()),
            "generator": "mlrecon.sim",
            "version": f"mlrecon {getattr(mlrecon, '__version__', '0')} sim {SIM_VERSION}",
        }
        if self.nwire is not None:
            md["phantom_definition"] = self.nwire.source
        return md

    def label_volume(self) -> Volume | None:
        """The truth label volume of the freehand phantom ({Ph}, metres), None for calibration scenes."""
        if self.phantom is None:
            return None
        return self.phantom.label_volume(self.config.label_spacing)

    def calibration(self) -> Calibration:
        """The true image-to-probe and lag."""
        return Calibration(self.probe.T_P_I.copy(), float(self.config.us_lag_s), 0.0, "simulator truth")

    # ----------------------------------------------------------------------------------------------
    def messages(self, progress: Any = None) -> Iterator[tuple[str, int, Any]]:
        """Yield (channel, log_time_ns, payload) in non-decreasing log time.

        Parameters
        ----------
        progress : callable, optional
            ``progress(done_s, total_s)`` called after each camera or tracker frame.
        """
        c = self.config
        if c.scene == "freehand":
            yield from self._freehand(progress)
        else:
            yield from self._tracked(progress)

    def _us_times(self) -> np.ndarray:
        """Acquisition times (s) of the B-mode frames whose log time (t + lag) lies in [0, seconds)."""
        c = self.config
        n = int(np.ceil(c.seconds * c.us_hz)) + 2
        t = np.arange(-int(np.ceil(max(c.us_lag_s, 0) * c.us_hz)) - 1, n) / c.us_hz
        lt = t + c.us_lag_s
        return t[(lt >= 0) & (lt < c.seconds) & (t >= 0)]

    def _bmode(
        self, T_Ph_P: np.ndarray, labels_fn: Any, echo_table: np.ndarray | None
    ) -> tuple[np.ndarray, ...]:
        us = self.probe.us
        grid = us.pixel_grid()
        pts = (grid @ (T_Ph_P @ self.probe.T_P_I).T)[..., :3]
        labels, inst = labels_fn(pts)
        echo = label_echo(labels, inst, echo_table)
        elevation = (T_Ph_P @ self.probe.T_P_I)[:3, 2]
        scat = tissue_scatterers(pts, elevation, self._speckle_seed)
        img = synthesize(labels, echo, us, self._rngs["speckle"], scatterers=scat)
        return img, labels

    def _freehand(self, progress: Any) -> Iterator[tuple[str, int, Any]]:
        c = self.config
        assert self.phantom is not None
        scene = self.scene
        depth_model, color_model = DepthNoiseModel(), ColorNoiseModel()
        sigma_bg = depth_model.sigma(scene.background.depth, scene.theta_bg).astype(np.float32)
        n_cam = max(int(np.floor(c.seconds * c.camera_hz - 1e-9)) + 1, 1)
        t_cam = np.arange(n_cam) / c.camera_hz
        gains = exposure_gains(n_cam, self._rngs["color"], color_model.gain_rms, c.camera_hz)
        flex = grip_flexion(t_cam, self._rngs["grip"])
        T_Ph_P_cam = self.trajectory.poses(t_cam)
        t_us = self._us_times()
        T_Ph_P_us = self.trajectory.poses(t_us) if len(t_us) else np.zeros((0, 4, 4))
        cal = self.calibration()
        ph_pose = Pose(scene.T_C_Ph.copy(), "camera")
        cam_info = CameraInfo(self.K.copy(), c.width, c.height, np.zeros(0), "camera")
        yield "/truth/image_to_probe", 0, cal
        yield "/truth/us_lag", 0, Scalar(float(c.us_lag_s), "us_lag_s")
        yield "/truth/phantom_pose", 0, ph_pose
        if c.write_calibration:
            yield (
                "/calibration/image_to_probe",
                0,
                Calibration(cal.image_to_probe.copy(), cal.lag_s, 0.0, "simulator truth"),
            )
            yield "/calibration/us_lag", 0, Scalar(float(c.us_lag_s), "us_lag_s")
        occ = [e for e in self.faults if e.kind == "occlusion"]

        def camera_frame(k: int) -> list[tuple[str, int, Any]]:
            t = float(t_cam[k])
            T_C_P = scene.T_C_Ph @ T_Ph_P_cam[k]
            slide = 0.0
            for e in occ:
                if e.t0 <= t < e.t1:
                    slide = float(np.clip(min(t - e.t0, e.t1 - t) / 0.2, 0.0, 1.0))
            fr = scene.render(T_C_P, flex[k], slide)
            # Depth noise std: cached for the static scene, recomputed only where the moving objects are.
            sigma = sigma_bg.copy()
            if fr.box is not None:
                u0, v0, u1, v1 = fr.box
                sl = (slice(v0, v1), slice(u0, u1))
                sigma[sl] = depth_model.sigma(fr.depth[sl], fr.theta[sl])
            depth = depth_model.apply(fr.depth, np.zeros(0), self.K, self._rngs["depth"], fr.theta, sigma)
            color = color_model.apply(fr.color, float(gains[k]), self._rngs["color"])
            active = [e.kind for e in self.faults if e.t0 <= t < e.t1]
            truth = {
                "t": t,
                "active": active,
                "visible_fraction": round(fr.visible_fraction, 4),
                "in_view": fr.probe_pixels > 0,
                "hidden": fr.visible_fraction < 0.05,
            }
            ns = _ns(t)
            if progress is not None:
                progress(t, c.seconds)
            return [
                ("/camera/calibration", ns, cam_info),
                ("/camera/color", ns, Image(color, "rgb8", "camera")),
                ("/camera/depth", ns, Image(depth, "32FC1", "camera")),
                ("/truth/probe_pose", ns, Pose(T_C_P, "camera")),
                ("/truth/probe_mask", ns, Image(fr.probe_mask.astype(np.uint8) * 255, "mono8", "camera")),
                ("/truth/probe_visibility", ns, Scalar(fr.visible_fraction, "visible_fraction")),
                ("/truth/faults", ns, Text(json.dumps(truth, sort_keys=True))),
            ]

        def us_frame(j: int) -> list[tuple[str, int, Any]]:
            assert self.phantom is not None
            img, labels = self._bmode(T_Ph_P_us[j], self.phantom.labels_at, self.phantom.echo_table())
            ns = _ns(float(t_us[j]) + c.us_lag_s)
            return [
                ("/us/image", ns, Image(img, "mono8", "image")),
                ("/truth/labels", ns, Image(labels, "mono8", "image")),
                ("/truth/us_probe_pose", ns, Pose(scene.T_C_Ph @ T_Ph_P_us[j], "camera")),
            ]

        yield from _merge(
            [(_ns(float(t)), 0, k) for k, t in enumerate(t_cam)],
            [(_ns(float(t) + c.us_lag_s), 1, j) for j, t in enumerate(t_us)],
            camera_frame,
            us_frame,
        )

    # ----------------------------------------------------------------------------------------------
    def _tracked_poses(self, t: np.ndarray) -> np.ndarray:
        """T_Ref_P (N, 4, 4) of the calibration scenes (the reference frame = the phantom / tank frame)."""
        rng_seed = int(self.config.seed)
        r = np.random.default_rng([rng_seed, 7])
        f = r.uniform(0.05, 0.25, (6, 3))
        ph = r.uniform(0, 2 * np.pi, (6, 3))

        def wander(i: int, amp: float) -> np.ndarray:
            return amp * np.mean(np.sin(2 * np.pi * f[i][None] * t[:, None] + ph[i][None]), axis=1) * 1.6

        if self.config.scene == "nwire":
            assert self.nwire is not None
            lo, hi = self.nwire.bounds()
            cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
            span_y = hi[1] - lo[1]
            x = cx + wander(0, 0.005)
            y = cy + wander(1, 0.35 * span_y)
            z = hi[2] + 0.009 + wander(2, 0.003)
            rot = np.stack(
                [wander(3, np.deg2rad(10)), wander(4, np.deg2rad(8)), wander(5, np.deg2rad(12))], 1
            )
            R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x_P = x, y_P = -y, z_P = -z (down)
        else:
            period = np.random.default_rng([rng_seed, 8]).uniform(1.2, 2.0)
            # Quasi-periodic reciprocation: the rate drifts by +-10 %, phase(t) = 2 pi / period * integral of
            # (1 + 0.1 sin(w t)) dt, analytic so that tracker and ultrasound times agree.
            w = 2 * np.pi * 0.07
            phase = 2 * np.pi / period * (t - 0.1 * (np.cos(w * t) - 1.0) / w)
            x = wander(0, 0.002)
            y = wander(1, 0.002)
            z = 0.025 + 0.008 * np.sin(phase)
            rot = np.stack([wander(3, np.deg2rad(3)), wander(4, np.deg2rad(3)), wander(5, np.deg2rad(5))], 1)
            R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
        R = R0[None] @ so3_exp(rot)
        return make_T(R, np.stack([x, y, z], axis=1))

    def _tracked(self, progress: Any) -> Iterator[tuple[str, int, Any]]:
        c = self.config
        n = max(int(np.floor(c.seconds * c.camera_hz - 1e-9)) + 1, 1)
        t_trk = np.arange(n) / c.camera_hz
        T_trk = self._tracked_poses(t_trk)
        t_us = self._us_times()
        T_us = self._tracked_poses(t_us) if len(t_us) else np.zeros((0, 4, 4))
        cal = self.calibration()
        yield "/truth/image_to_probe", 0, cal
        yield "/truth/us_lag", 0, Scalar(float(c.us_lag_s), "us_lag_s")
        yield "/truth/phantom_pose", 0, Pose(np.eye(4), "reference")
        wires = self.nwire.wires if self.nwire is not None else []

        def labels_fn(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            if c.scene == "nwire":
                d = wire_distance(p, wires)
                lab = np.where(d[..., 0] <= 0.0004, REFLECTOR, WATER).astype(np.uint8)
            else:
                z = p[..., 2]  # a 1 mm thick bright bottom plate, nothing coupled below it
                lab = np.where(z > 0.0, WATER, np.where(z > -0.001, REFLECTOR, BACKGROUND)).astype(np.uint8)
            return lab, np.full(lab.shape, -1, np.int16)

        def tracker_frame(k: int) -> list[tuple[str, int, Any]]:
            if progress is not None:
                progress(float(t_trk[k]), c.seconds)
            return [("/tracker/probe_to_reference", _ns(float(t_trk[k])), Pose(T_trk[k], "reference"))]

        def us_frame(j: int) -> list[tuple[str, int, Any]]:
            img, labels = self._bmode(T_us[j], labels_fn, None)
            ns = _ns(float(t_us[j]) + c.us_lag_s)
            out: list[tuple[str, int, Any]] = [
                ("/us/image", ns, Image(img, "mono8", "image")),
                ("/truth/labels", ns, Image(labels, "mono8", "image")),
                ("/truth/us_probe_pose", ns, Pose(T_us[j], "reference")),
            ]
            if wires:
                uv = wire_intersections(T_us[j] @ self.probe.T_P_I, wires)
                pts = [
                    {"wire": w.name, "u": round(float(a), 3), "v": round(float(b), 3)}
                    for w, (a, b) in zip(wires, uv, strict=True)
                    if np.isfinite(a)
                ]
                out.append(("/truth/nwire_points", ns, Text(json.dumps(pts))))
            return out

        yield from _merge(
            [(_ns(float(t)), 0, k) for k, t in enumerate(t_trk)],
            [(_ns(float(t) + c.us_lag_s), 1, j) for j, t in enumerate(t_us)],
            tracker_frame,
            us_frame,
        )


class _Prefetch:
    """Compute ``fn(0), fn(1), ...`` in order on one worker thread, up to ``lookahead`` ahead of the reader.

    One worker per stream keeps each stream's random generators consumed in the same order as a plain
    loop, so the output is identical; numpy, scipy and zstd release the GIL, so the camera stream, the
    ultrasound stream and the writer overlap on a multi-core machine.
    """

    def __init__(self, fn: Any, n: int, lookahead: int = 4) -> None:
        self._fn, self._n, self._look = fn, n, lookahead
        self._pool = ThreadPoolExecutor(max_workers=1)
        self._futures: deque[Future[Any]] = deque()
        self._next = 0
        self._fill()

    def _fill(self) -> None:
        while self._next < self._n and len(self._futures) < self._look:
            self._futures.append(self._pool.submit(self._fn, self._next))
            self._next += 1

    def get(self) -> Any:
        fut = self._futures.popleft()
        self._fill()
        return fut.result()

    def close(self) -> None:
        for f in self._futures:
            f.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)


def _merge(
    a: list[tuple[int, int, int]], b: list[tuple[int, int, int]], fa: Any, fb: Any
) -> Iterator[tuple[str, int, Any]]:
    """Interleave two frame schedules (log_ns, stream, index) in log-time order; each stream's frames are
    computed in index order on its own worker thread (see :class:`_Prefetch`)."""
    pa, pb = _Prefetch(fa, len(a)), _Prefetch(fb, len(b))
    try:
        for _ns_t, stream, _idx in heapq.merge(a, b):
            yield from (pa.get() if stream == 0 else pb.get())
    finally:
        pa.close()
        pb.close()


def labels_path_for(out: str | Path) -> Path:
    """``rec.mcap`` -> ``rec.labels.nrrd`` beside it."""
    p = Path(out)
    stem = p.name[: -len(".mcap")] if p.name.endswith(".mcap") else p.name
    return p.with_name(stem + ".labels.nrrd")


def write_recording(
    config: SimConfig,
    out: str | Path,
    *,
    compression: str = "zstd",
    write_labels: bool = True,
    progress: Any = None,
) -> dict[str, Any]:
    """Simulate into an MCAP file (and the truth label volume beside it).

    Returns
    -------
    dict
        Summary: output paths, message counts per channel, bytes, metadata.
    """
    from mlrecon.io.mcap_io import Recorder

    sim = Simulation(config)
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise UserError(f"{out.parent}: output folder does not exist")
    counts: dict[str, int] = {}
    with Recorder(out, compression=compression) as rec:
        rec.add_metadata("scene", sim.metadata())
        for topic, t, payload in sim.messages(progress):
            rec.write(topic, t, payload)
            counts[topic] = counts.get(topic, 0) + 1
    result: dict[str, Any] = {
        "out": str(out),
        "bytes": out.stat().st_size,
        "messages": dict(sorted(counts.items())),
        "metadata": sim.metadata(),
    }
    vol = sim.label_volume() if write_labels else None
    if vol is not None:
        from mlrecon.io.volume_io import write_volume

        lp = labels_path_for(out)
        write_volume(lp, vol)
        result["labels"] = str(lp)
    return result
