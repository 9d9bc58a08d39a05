"""``reinit.global``: global pose search that gives the tracker its first pose and re-seeds it."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from mlrecon.runtime.messages import CameraInfo, DivergenceCheck, Image, Pose
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage, register_stage
from mlrecon.track.global_search import SearchResult, global_search
from mlrecon.track.probe_model import TimeBuffer, param_values, probe_mesh_from_context
from mlrecon.track.view_model import cached_view_model


def twin_decided(res: SearchResult, min_margin: float, min_pixels: int) -> bool:
    """Whether the search's 180-degree twin decision can be trusted: the mesh looks the same as its twin
    from here (under ``min_pixels`` differing pixels even unoccluded: nothing to decide), or the twin test
    saw at least ``min_pixels`` and decided by at least ``min_margin``. When the parts that tell the twins
    apart are hidden (by the hand), or the costs are too close, the pose is a coin flip: not trusted."""
    n_all, n_visible = res.twin_pixels
    if n_all < min_pixels:
        return True
    return n_visible >= min_pixels and bool(res.twin_margin >= min_margin)


@register_stage("reinit.global")
class GlobalReinit(Stage):
    """On every diverged check (including "tracker has no pose", which gives the first pose), search the
    probe's pose from the current mask and RGB-D frame: hypotheses over the view sphere x in-plane rotations,
    translation from the masked depth, a short ICG refinement and a rendered mask/depth score. Emits exactly
    one pose per diverged check at the check's log time: the best pose, or missing when its score is under
    ``min_score``."""

    @property
    def pv(self) -> dict[str, Any]:
        return param_values(self)

    inputs = {
        "divergence": InputPort(DivergenceCheck, "divergence checks (acts on diverged ones)"),
        "mask": InputPort(Image, "probe mask (mono8)"),
        "color": InputPort(Image, "RGB frames (rgb8)"),
        "depth": InputPort(Image, "depth (32FC1, metres)"),
        "calibration": InputPort(CameraInfo, "camera intrinsics"),
    }
    outputs = {"pose": OutputPort(Pose, "re-initialised T_C_P (missing if the search failed)")}
    params = {
        "n_views": Param(int, 500, "view-model viewpoints (shared cache with track.icg)", min=20),
        "n_points": Param(int, 200, "points per view", min=20),
        "n_inplane": Param(int, 12, "in-plane rotations per view", min=1),
        "n_candidates": Param(int, 96, "coarse hypotheses given a quick refinement", min=1),
        "n_refine": Param(int, 3, "hypotheses fully refined and render-scored", min=1),
        "min_score": Param(float, 0.45, "lowest rendered score accepted", min=0.0, max=1.0),
        "min_margin": Param(
            float,
            0.05,
            "reject when a rival pose (10 mm / 10 deg away, not the twin) scores within this of the best",
            min=0.0,
            max=1.0,
        ),
        "twin_min_margin": Param(
            float,
            0.1,
            "reject when the twin test decides by less than this (0..1) or on under twin_min_pixels pixels",
            min=0.0,
            max=1.0,
        ),
        "twin_min_pixels": Param(
            int, 10, "fewest visible pixels telling the pose from its 180-degree twin", min=0
        ),
        "axis_shifts": Param(
            list,
            [-0.4, -0.2, 0.2, 0.4],
            "extra translations along the probe axis, fractions of its length (the hand hides one end)",
        ),
        "occluded_cost": Param(
            float, 0.5, "coarse cost of a model point hidden behind the hand (1 = a miss)", min=0.0, max=1.0
        ),
        "refine_region": Param(bool, False, "use the colour contour term in the search's refinement"),
        "d_min": Param(float, 0.1, "nearest valid depth, metres", min=0.0),
        "d_max": Param(float, 2.0, "farthest valid depth, metres", min=0.0),
    }

    def setup(self) -> None:
        self.mesh = probe_mesh_from_context(self.context)
        n = int(self.pv["n_points"])
        self.vm = cached_view_model(
            self.mesh, self.context.cache_dir, n_views=int(self.pv["n_views"]), n_surface=n, n_contour=n
        )
        self.K: np.ndarray | None = None
        self.masks = TimeBuffer(8)
        self.colors = TimeBuffer(16)
        self.depths = TimeBuffer(16)
        self.last_score = float("nan")
        self.last_result: SearchResult | None = None

    def search(self, t: int) -> Pose:
        m, c, d = self.masks.get(t), self.colors.get(t), self.depths.get(t)
        if self.K is None or not isinstance(m, Image) or not isinstance(d, Image):
            return Pose.missing()
        res = global_search(
            self.vm,
            self.mesh,
            m.data,
            d.data,
            c.data if isinstance(c, Image) else None,
            self.K,
            n_inplane=int(self.pv["n_inplane"]),
            n_candidates=int(self.pv["n_candidates"]),
            n_refine=int(self.pv["n_refine"]),
            d_min=float(self.pv["d_min"]),
            d_max=float(self.pv["d_max"]),
            axis_shifts=tuple(float(a) for a in self.pv["axis_shifts"]),
            occluded_cost=float(self.pv["occluded_cost"]),
            occluded_contour=True,
            refine_region=bool(self.pv["refine_region"]),
        )
        self.last_score = res.score
        self.last_result = res
        if res.T is None or res.score < float(self.pv["min_score"]):
            return Pose.missing()
        if res.score - res.rival_score < float(self.pv["min_margin"]):
            return Pose.missing()
        if not twin_decided(res, float(self.pv["twin_min_margin"]), int(self.pv["twin_min_pixels"])):
            return Pose.missing()
        return Pose(res.T)

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        t = log_time_ns
        if port == "calibration":
            self.K = np.asarray(payload.K, float)
            return []
        if port == "divergence":
            if not payload.diverged:
                return []
            return [Out("pose", t, self.search(t))]
        {"mask": self.masks, "color": self.colors, "depth": self.depths}[port].put(t, payload)
        return []
