"""``reinit.global``: global pose search that gives the tracker its first pose and re-seeds it."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from mlrecon.geometry.transforms import make_T, rotation_angle, so3_exp
from mlrecon.runtime.messages import CameraInfo, DivergenceCheck, Image, Pose
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage, register_stage
from mlrecon.stages.detect import TWIN_REASON
from mlrecon.track.global_search import SearchResult, global_search, render_score, rival_score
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


FLIP = make_T(so3_exp(np.array([0.0, 0.0, np.pi])), np.zeros(3))
"""A turn of 180 degrees about the probe's long axis (z of {P}): a pose's twin is ``T @ FLIP``."""


def twin_by_prior(T: np.ndarray, T_prior: np.ndarray, max_deg: float) -> bool | None:
    """Which of pose ``T`` (4, 4) and its 180-degree twin ``T @ FLIP`` continues a recent trusted pose
    ``T_prior`` (4, 4): True for ``T``, False for the twin, None when neither is within ``max_deg`` degrees
    of its rotation (the probe turned too much since, or the search is off in another way)."""
    a = float(np.degrees(rotation_angle(T_prior[:3, :3].T @ T[:3, :3])))
    b = float(np.degrees(rotation_angle(T_prior[:3, :3].T @ (T @ FLIP)[:3, :3])))
    if min(a, b) > max_deg:
        return None
    return a <= b


@register_stage("reinit.global")
class GlobalReinit(Stage):
    """On every diverged check (including "tracker has no pose", which gives the first pose), search the
    probe's pose from the current mask and RGB-D frame: hypotheses over the view sphere x in-plane rotations,
    translation from the masked depth, a short ICG refinement and a rendered mask/depth score. Emits exactly
    one pose per diverged check at the check's log time: the best pose, or missing when the search is not
    sure (score under ``min_score``, a rival within ``min_margin``, or the 180-degree twin undecided).

    Where the tracker's raw poses are wired (optional ``pose`` port, ``/probe/pose/raw``), the raw pose at
    the last consistent check, once ``prior_min_checks`` checks in a row since the last divergence were
    consistent (one consistent check after a wrong re-initialisation proves little), is a *trusted
    prior*: when the frame cannot tell the best pose from its 180-degree twin (the parts that differ are
    under the hand) and that prior is at most ``prior_max_age_s`` old, the one of the two within
    ``prior_max_deg`` of its rotation is taken (a hand-held probe does not turn half a turn about its
    axis in that time); when the frame decides the twin against such a prior, the pose is missing. A
    divergence "the 180-degree twin fits better" drops the prior (the tracked pose it came from was the
    twin)."""

    @property
    def pv(self) -> dict[str, Any]:
        return param_values(self)

    inputs = {
        "divergence": InputPort(DivergenceCheck, "divergence checks (acts on diverged ones)"),
        "mask": InputPort(Image, "probe mask (mono8)"),
        "color": InputPort(Image, "RGB frames (rgb8)"),
        "depth": InputPort(Image, "depth (32FC1, metres)"),
        "calibration": InputPort(CameraInfo, "camera intrinsics"),
        "pose": InputPort(
            Pose,
            "the tracker's raw poses (/probe/pose/raw): the one at the last consistent check decides an "
            "undecidable 180-degree twin",
            optional=True,
        ),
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
            "reject when a rival pose (see rival_m, rival_deg; not the twin) scores within this of the best",
            min=0.0,
            max=1.0,
        ),
        "rival_m": Param(
            float,
            0.015,
            "a rival is a refined pose farther than this from the best and its twin, metres",
            min=0.0,
        ),
        "rival_deg": Param(float, 20.0, "... or turned by more than this, degrees", min=0.0),
        "twin_min_margin": Param(
            float,
            0.1,
            "reject when the twin test decides by less than this (0..1) or on under twin_min_pixels pixels",
            min=0.0,
            max=1.0,
        ),
        "twin_min_pixels": Param(
            int, 20, "fewest visible pixels telling the pose from its 180-degree twin", min=0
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
        "agree_gap_s": Param(
            float,
            0.5,
            "a rival within min_margin is overruled when the previous search, at most this long before (s), "
            "found the same pose (within agree_m, agree_deg); 0: off",
            min=0.0,
        ),
        "agree_m": Param(float, 0.015, "two searches agree within this translation, metres", min=0.0),
        "agree_deg": Param(float, 20.0, "two searches agree within this rotation, degrees", min=0.0),
        "prior_max_age_s": Param(
            float,
            2.0,
            "a trusted pose (raw pose at a consistent check) this recent (s) decides the twin; 0: off",
            min=0.0,
        ),
        "prior_min_checks": Param(
            int,
            3,
            "a raw pose is trusted only after this many consistent checks in a row since the last divergence",
            min=1,
        ),
        "prior_max_deg": Param(
            float,
            60.0,
            "the chosen twin must be within this of the trusted pose's rotation, degrees",
            min=0.0,
        ),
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
        self.raws = TimeBuffer(64)
        self.trusted: tuple[int, np.ndarray] | None = None
        self.consistent_run = 0  # consecutive consistent checks with a valid raw pose since a divergence
        self.last_score = float("nan")
        self.last_result: SearchResult | None = None
        self.last_reason = ""
        self.previous: tuple[int, np.ndarray] | None = None  # the last search's best pose (score passed)

    def _prior(self, t: int) -> np.ndarray | None:
        """The trusted pose (4, 4) if it is recent enough at ``t``, else None."""
        age = float(self.pv["prior_max_age_s"])
        if self.trusted is None or age <= 0 or (t - self.trusted[0]) * 1e-9 > age:
            return None
        return self.trusted[1]

    def _agree(self, T: np.ndarray, T_prev: np.ndarray) -> bool:
        """Whether two searches' best poses (4, 4) are the same hypothesis: within ``agree_m`` and
        ``agree_deg``."""
        dt = float(np.linalg.norm(T[:3, 3] - T_prev[:3, 3]))
        da = float(np.degrees(rotation_angle(T_prev[:3, :3].T @ T[:3, :3])))
        return dt <= float(self.pv["agree_m"]) and da <= float(self.pv["agree_deg"])

    def _refuse(self, reason: str) -> Pose:
        self.last_reason = reason
        return Pose.missing()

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
        self.last_reason = "accepted"
        if res.T is None or res.score < float(self.pv["min_score"]):
            self.previous = None
            return self._refuse("score")
        prev, self.previous = self.previous, (t, res.T)
        rival = res.rival_score  # a result without its refined poses keeps the search's own rival
        if res.tried:
            rival = rival_score(res.T, res.tried, float(self.pv["rival_m"]), float(self.pv["rival_deg"]))
        if res.score - rival < float(self.pv["min_margin"]):
            gap = float(self.pv["agree_gap_s"])
            if prev is None or gap <= 0 or (t - prev[0]) * 1e-9 > gap or not self._agree(res.T, prev[1]):
                return self._refuse("rival")
            self.last_reason = "rival, but the previous search agrees"
        T = res.T
        prior = self._prior(t)
        keep = None if prior is None else twin_by_prior(T, prior, float(self.pv["prior_max_deg"]))
        if twin_decided(res, float(self.pv["twin_min_margin"]), int(self.pv["twin_min_pixels"])):
            if keep is False:
                return self._refuse("twin against the prior")
            return Pose(T)
        if keep is None:
            return self._refuse("twin undecided")
        if not keep:
            T = T @ FLIP
            score = render_score(
                self.mesh,
                T,
                m.data != 0,
                np.asarray(d.data, np.float64),
                self.K,
                color=c.data if isinstance(c, Image) else None,
            )[0]
            if score < float(self.pv["min_score"]):
                return self._refuse("score")
        self.last_reason = "twin by the prior"
        return Pose(T)

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        t = log_time_ns
        if port == "calibration":
            self.K = np.asarray(payload.K, float)
            return []
        if port == "divergence":
            if not payload.diverged:
                raw = self.raws.get(t)
                if payload.valid and isinstance(raw, Pose) and raw.valid:
                    self.consistent_run += 1
                    if self.consistent_run >= int(self.pv["prior_min_checks"]):
                        self.trusted = (t, np.asarray(raw.T, float))
                return []
            self.consistent_run = 0
            if payload.reason == TWIN_REASON:
                self.trusted = None  # the pose it came from was the twin
            return [Out("pose", t, self.search(t))]
        {"mask": self.masks, "color": self.colors, "depth": self.depths, "pose": self.raws}[port].put(
            t, payload
        )
        return []
