"""``detect.divergence``: the paper's divergence detector between segmentation and tracking."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from mlrecon.render.mesh import bounding_box_dims
from mlrecon.render.rasterizer import render
from mlrecon.runtime.messages import CameraInfo, DivergenceCheck, Image, Pose
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage, register_stage
from mlrecon.track.divergence import (
    check,
    divergence_threshold,
    tracked_centroid_bbox,
    tracked_centroid_visible,
    visual_centroid,
)
from mlrecon.track.probe_model import TimeBuffer, param_values, probe_mesh_from_context
from mlrecon.track.twin import FLIP, looks_half_turn_symmetric, twin_costs

TWIN_REASON = "the 180-degree twin fits better"


@register_stage("detect.divergence")
class DivergenceDetector(Stage):
    """Compare the visual centroid of the probe (mask + depth in [d_min, d_max], back-projected) with the
    tracked centroid (the probe mesh at the tracked pose of the same frame); divergence when their distance
    exceeds (||d_M|| / 2) * eta + delta_0. Runs at the mask's cadence (about 3 Hz) and publishes every check.
    A tracker without a pose while the probe is visible counts as diverged (it needs a (re)initialisation);
    a probe that is not visible gives an invalid, non-diverged check.

    Besides the paper's centroid test, which cannot see a pose turned by 180 degrees about the probe's long
    axis (its centroid is nearly the same), the twin test (``twin_check``) compares the tracked pose with
    its 180-degree twin on the pixels where their renderings differ (:func:`~mlrecon.track.twin.twin_costs`,
    with the colour frame where ``color`` is wired): when the twin costs less by more than ``twin_margin``
    on ``twin_checks`` consecutive checks, over at least ``twin_min_pixels`` differing pixels, the check is
    diverged with the reason "the 180-degree twin fits better" and the tracker is re-initialised. A mesh
    that looks the same turned half a turn about its axis
    (:func:`~mlrecon.track.twin.looks_half_turn_symmetric`, measured once at setup) has no twin the camera
    can tell: the twin test is off for it (said once in the log), so that noise does not flip its track."""

    @property
    def pv(self) -> dict[str, Any]:
        return param_values(self)

    inputs = {
        "mask": InputPort(Image, "probe mask (mono8, non-zero = probe)", cadence_hz=3.0),
        "depth": InputPort(Image, "depth (32FC1, metres)"),
        "calibration": InputPort(CameraInfo, "camera intrinsics"),
        "pose": InputPort(Pose, "tracked pose T_C_P at the frame times (the tracker's raw output)"),
        "color": InputPort(Image, "RGB frames (rgb8) for the twin test", optional=True),
    }
    outputs = {
        "divergence": OutputPort(DivergenceCheck, "every check: centroids, distance, threshold, verdict")
    }
    params = {
        "d_min": Param(float, 0.1, "nearest valid depth, metres", min=0.0),
        "d_max": Param(float, 2.0, "farthest valid depth, metres", min=0.0),
        "eta": Param(float, 0.8, "threshold factor on the half bounding-box diagonal", min=0.0),
        "delta_0": Param(float, 0.030, "threshold offset, metres", min=0.0),
        "min_pixels": Param(int, 50, "fewest valid mask pixels for the probe to count as visible", min=1),
        "tracked_centroid": Param(
            str,
            "visible",
            "visible: mean of the rendered visible surface (matches c_vis); bbox: bounding-box centre",
            choices=("visible", "bbox"),
        ),
        "twin_check": Param(bool, True, "also test the tracked pose against its 180-degree twin"),
        "twin_margin": Param(float, 0.2, "twin test: cost difference (0..1) the twin must win by", min=0.0),
        "twin_min_pixels": Param(int, 20, "twin test: fewest differing pixels to decide", min=1),
        "twin_checks": Param(int, 2, "twin test: consecutive checks the twin must win", min=1),
    }

    def setup(self) -> None:
        self.mesh = probe_mesh_from_context(self.context)
        self.threshold = divergence_threshold(
            bounding_box_dims(self.mesh), float(self.pv["eta"]), float(self.pv["delta_0"])
        )
        self.K: np.ndarray | None = None
        self.size = (0, 0)
        self.masks = TimeBuffer(8)
        self.depths = TimeBuffer(16)
        self.poses = TimeBuffer(64)
        self.colors = TimeBuffer(16)
        self.done: set[int] = set()
        self.twin_wins = 0
        self.twin_check = bool(self.pv["twin_check"])
        if self.twin_check:
            symmetric, geo, col = looks_half_turn_symmetric(self.mesh)
            if symmetric:
                self.twin_check = False
                self.context.log(
                    f"twin check off: the probe mesh looks the same turned 180 deg about its axis "
                    f"({100 * geo:.2f} % of its surface differs by more than 2 mm, {100 * col:.2f} % in "
                    "colour), so a track's twin cannot be told from the camera"
                )

    def _twin_fits_better(self, pose: Pose, mask: np.ndarray, depth: np.ndarray, t: int) -> bool:
        """One twin test (see the class docstring); True when the twin has won ``twin_checks`` in a row."""
        assert self.K is not None
        c = self.colors.get(t)
        color = c.data if isinstance(c, Image) else None
        T = np.asarray(pose.T, float)
        own, twin, n = twin_costs(self.mesh, T, T @ FLIP, mask != 0, depth, self.K, color)
        won = n >= int(self.pv["twin_min_pixels"]) and own - twin > float(self.pv["twin_margin"])
        self.twin_wins = self.twin_wins + 1 if won else 0
        if self.twin_wins >= int(self.pv["twin_checks"]):
            self.twin_wins = 0
            return True
        return False

    def _centroid_tracked(self, pose: Pose) -> np.ndarray | None:
        if not pose.valid:
            return None
        T = np.asarray(pose.T, float)
        if self.pv["tracked_centroid"] == "visible" and self.K is not None:
            r = render(self.mesh, T, self.K, self.size[0], self.size[1])
            c = tracked_centroid_visible(
                r.depth, self.K, self.pv["d_min"], self.pv["d_max"], int(self.pv["min_pixels"])
            )
            if c is not None:
                return c
        return tracked_centroid_bbox(T, self.mesh.vertices)

    def _try(self, t: int) -> list[Out]:
        if t in self.done or self.K is None:
            return []
        m, d, p = self.masks.get(t), self.depths.get(t), self.poses.get(t)
        if m is None or d is None or p is None:
            return []
        assert isinstance(m, Image) and isinstance(d, Image) and isinstance(p, Pose)
        self.done.add(t)
        if len(self.done) > 64:
            self.done = set(sorted(self.done)[-32:])
        c_vis, _ = visual_centroid(
            m.data, d.data, self.K, self.pv["d_min"], self.pv["d_max"], int(self.pv["min_pixels"])
        )
        v = check(c_vis, self._centroid_tracked(p), self.threshold)
        if v.valid and not v.diverged and self.twin_check:
            if self._twin_fits_better(p, m.data, d.data, t):
                v.diverged, v.reason = True, TWIN_REASON
        elif v.diverged or not v.valid:
            self.twin_wins = 0
        msg = DivergenceCheck(v.visual, v.tracked, v.distance_m, v.threshold_m, v.diverged, v.valid, v.reason)
        return [Out("divergence", t, msg)]

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        t = log_time_ns
        if port == "calibration":
            self.K = np.asarray(payload.K, float)
            self.size = (int(payload.width), int(payload.height))
            return []
        {"mask": self.masks, "depth": self.depths, "pose": self.poses, "color": self.colors}[port].put(
            t, payload
        )
        if port == "mask" or t in self.masks.items:
            return self._try(t)
        return []
