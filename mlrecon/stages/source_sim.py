"""``source.sim``: the simulator as a source stage (a simulated live camera, probe and ultrasound)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from mlrecon.errors import UserError
from mlrecon.runtime.messages import Calibration, CameraInfo, Image, Pose, Scalar, Text
from mlrecon.runtime.stage import Out, OutputPort, Param, Stage, StageConfigError, register_stage

# Output port -> the channel of the simulator it carries (the default graph wires them to these names).
PORT_CHANNEL: dict[str, str] = {
    "color": "/camera/color",
    "depth": "/camera/depth",
    "camera_info": "/camera/calibration",
    "us_image": "/us/image",
    "tracker_pose": "/tracker/probe_to_reference",
    "calibration": "/calibration/image_to_probe",
    "us_lag": "/calibration/us_lag",
    "truth_probe_pose": "/truth/probe_pose",
    "truth_us_probe_pose": "/truth/us_probe_pose",
    "truth_probe_mask": "/truth/probe_mask",
    "truth_probe_visibility": "/truth/probe_visibility",
    "truth_faults": "/truth/faults",
    "truth_labels": "/truth/labels",
    "truth_image_to_probe": "/truth/image_to_probe",
    "truth_us_lag": "/truth/us_lag",
    "truth_phantom_pose": "/truth/phantom_pose",
    "truth_nwire_points": "/truth/nwire_points",
}
CHANNEL_PORT = {c: p for p, c in PORT_CHANNEL.items()}


@register_stage("source.sim")
class SimSource(Stage):
    """Simulate an RGB-D camera watching a freehand ultrasound scan of a phantom (or a tracked N-wire /
    water-tank calibration scene), with ground truth on the ``truth_*`` ports. Same generation as
    ``mlrecon simulate``: the same params and seed give the same messages. The probe mesh comes from the
    ``probe_mesh`` param, else the ``probe.mesh`` setting, else the generated default probe."""

    outputs = {
        "color": OutputPort(Image, "rgb8 (H, W, 3) camera colour"),
        "depth": OutputPort(Image, "32FC1 (H, W) depth, metres, 0 = no measurement"),
        "camera_info": OutputPort(CameraInfo, "camera intrinsics, every frame"),
        "us_image": OutputPort(Image, "mono8 B-mode frame, logged at acquisition time + lag"),
        "tracker_pose": OutputPort(Pose, "T_Ref_P from a tracker (nwire and water-tank scenes)"),
        "calibration": OutputPort(Calibration, "image-to-probe in force (the truth), once at t = 0"),
        "us_lag": OutputPort(Scalar, "ultrasound lag in force, seconds, once"),
        "truth_probe_pose": OutputPort(Pose, "true T_C_P at every camera frame"),
        "truth_us_probe_pose": OutputPort(Pose, "true probe pose at each B-mode frame's acquisition time"),
        "truth_probe_mask": OutputPort(Image, "mono8 0/255 visible probe pixels"),
        "truth_probe_visibility": OutputPort(Scalar, "visible fraction of the probe, 0..1"),
        "truth_faults": OutputPort(Text, "JSON per camera frame: active faults, visibility, in_view, hidden"),
        "truth_labels": OutputPort(Image, "mono8 label slice aligned with each B-mode frame"),
        "truth_image_to_probe": OutputPort(Calibration, "true T_P_I and lag, once"),
        "truth_us_lag": OutputPort(Scalar, "true ultrasound lag, seconds, once"),
        "truth_phantom_pose": OutputPort(Pose, "T_C_Ph (freehand) or T_Ref_Ph (tracked scenes), once"),
        "truth_nwire_points": OutputPort(Text, "JSON per B-mode frame: wire crossings (u, v) in pixels"),
    }
    params = {
        "scene": Param(str, "freehand", "what to simulate", choices=("freehand", "nwire", "water-tank")),
        "mode": Param(str, "linear", "scan mode", choices=("linear", "back-and-forth", "spiral", "free")),
        "phantom": Param(str, "A", "phantom A, B or C", choices=("A", "B", "C")),
        "seconds": Param(float, 10.0, "duration of message time, seconds", min=0.1, max=3600.0),
        "seed": Param(int, 0, "simulation seed (-1: draw one from the stage's generator)", min=-1),
        "resolution": Param(str, "640x480", "camera resolution WIDTHxHEIGHT"),
        "faults": Param(list, [], "faults to inject: occlusion, out-of-view, rapid"),
        "us_lag_s": Param(float, 0.03, "ultrasound lag behind the camera, seconds", min=-1.0, max=1.0),
        "camera_hz": Param(float, 30.0, "camera rate, Hz", min=1.0, max=120.0),
        "us_hz": Param(float, 20.0, "B-mode rate, Hz", min=1.0, max=200.0),
        "probe_mesh": Param(
            str, "", "probe STL in mm (default: setting probe.mesh, else generated)", path=True
        ),
        "probe_mesh_frame": Param(
            str, "auto", "auto: find the face from the shape; as-is: STL is in {P}", choices=("auto", "as-is")
        ),
        "phantom_config": Param(str, "", "PLUS XML with a PhantomDefinition (nwire scene)", path=True),
    }

    def setup(self) -> None:
        from mlrecon.sim.recording import SimConfig, Simulation, parse_resolution

        p = self.config
        try:
            w, h = parse_resolution(p["resolution"])
            mesh = p["probe_mesh"] or self.context.setting("probe.mesh", "") or ""
            mesh_path = str(self.context.resolve_path(mesh)) if mesh else None
            cfgp = p["phantom_config"]
            seed = int(p["seed"]) if p["seed"] >= 0 else int(self.context.rng.integers(2**31))
            faults = p["faults"]
            if not all(isinstance(f, str) for f in faults):
                raise UserError(f"faults must be a list of names, got {faults!r}")
            self.sim_config = SimConfig(
                scene=p["scene"],
                mode=p["mode"],
                phantom=p["phantom"],
                seconds=float(p["seconds"]),
                seed=seed,
                width=w,
                height=h,
                camera_hz=float(p["camera_hz"]),
                us_hz=float(p["us_hz"]),
                us_lag_s=float(p["us_lag_s"]),
                faults=tuple(faults),
                probe_mesh=mesh_path,
                probe_mesh_frame=p["probe_mesh_frame"],
                phantom_config=str(self.context.resolve_path(cfgp)) if cfgp else None,
            )
            self.sim = Simulation(self.sim_config)
        except UserError as e:
            raise StageConfigError(f"stage {self.name!r}: {e}") from None

    def generate(self) -> Iterator[Out]:
        wired: Any = getattr(self.context, "outputs", None)
        for channel, t, payload in self.sim.messages():
            port = CHANNEL_PORT.get(channel)
            if port is None or (wired and port not in wired):
                continue
            yield Out(port, t, payload)
