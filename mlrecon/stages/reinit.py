"""``reinit.global``: global pose search that gives the tracker its first pose and re-seeds it."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from mlrecon.geometry.transforms import pose_difference, rotation_angle
from mlrecon.render.mesh import Mesh
from mlrecon.render.rasterizer import render
from mlrecon.runtime.messages import CameraInfo, DivergenceCheck, Image, Pose, Scalar
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage, register_stage
from mlrecon.stages.detect import TWIN_REASON
from mlrecon.track.global_search import SearchResult, global_search, polish, render_score, rival_score
from mlrecon.track.probe_model import TimeBuffer, param_values, probe_mesh_from_context
from mlrecon.track.twin import FLIP, looks_half_turn_symmetric, twin_costs
from mlrecon.track.view_model import cached_view_model

# what a refusal reason of :meth:`GlobalReinit.search` means, for the log
REFUSALS = {
    "score": "the best pose scores under min_score",
    "no search": "the mask has too few pixels with valid depth to search",
    "twin by the prior scores low": "the twin the last trusted pose asks for scores under min_score",
    "rival": "a different pose scores within min_margin of the best and the previous search does not agree",
    "twin against the prior": "the frame decides the 180-degree twin against the last trusted pose",
    "twin undecided": "the frame does not decide the 180-degree twin (the parts that tell it hidden, or "
    "their costs too close)",
    "probe mostly hidden": "too little of the best pose's rendered probe is visible (min_visible)",
    "half hidden, not confirmed": "under agree_below_visible of the best pose's rendered probe is visible "
    "and the previous search does not agree with it",
    "twin undecided, probe mostly hidden": "the 180-degree twin is undecided and under undecided_min_visible "
    "of the probe is visible",
}


def twin_decided(
    res: SearchResult,
    min_margin: float,
    min_pixels: int,
    voter_min_pixels: int = 10,
    single_min_pixels: int = 20,
) -> bool:
    """Whether the frame decides the search's 180-degree twin: at least ``min_pixels`` pixels that tell the
    pose from its twin are visible, and every vote of the twin test (``res.twin_votes``, the test at the
    search's best poses near it; ``res.twin_margin`` alone without votes) that sees at least
    ``voter_min_pixels`` differing pixels of its own (the others abstain) picks the same twin by at least
    ``min_margin``; where only one vote counts, the single test needs ``single_min_pixels`` visible
    differing pixels (its floor before the votes: two or more agreeing votes guard a decision on fewer).
    Otherwise the twin is *undecided*: the parts
    that tell the twins apart are hidden (by the hand), the costs are too close, a pose error of a degree
    or two flips the test, or the mesh looks the same as its twin from here (under ``min_pixels``
    differing pixels: a coin flip, not a decision)."""
    n_all, n_visible = res.twin_pixels
    if n_all < min_pixels or n_visible < min_pixels:
        return False
    votes = [(v, n) for v, n in (res.twin_votes or [(res.twin_margin, n_visible)]) if n >= voter_min_pixels]
    if len(votes) == 1 and min(n_visible, votes[0][1]) < single_min_pixels:
        return False
    return bool(votes) and all(bool(v >= min_margin) for v, _n in votes)


def visible_fraction(
    mesh: Mesh, T: np.ndarray, depth: np.ndarray, K: np.ndarray, occlusion_m: float = 0.004
) -> float:
    """Fraction (0..1) of the mesh's rendered pixels at pose ``T`` (4, 4) that are not behind a nearer
    measurement of ``depth`` (H, W) metres by more than ``occlusion_m``: how much of the probe the camera
    sees (0 when it renders no pixel)."""
    H, W = depth.shape
    r = render(mesh, T, K, W, H)
    n = int(r.mask.sum())
    if n == 0:
        return 0.0
    hidden = r.mask & (depth > 0) & (depth < r.depth - occlusion_m)
    return float(n - int(hidden.sum())) / n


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
    sure (score under ``min_score``, a rival within ``min_margin``, the 180-degree twin undecided, or a
    frame-decided pose with under ``min_visible`` of its rendered probe visible: with the hand over three
    quarters of the probe the rendered scores of poses a quarter turn apart are within a few
    hundredths). The log says why a search gave no pose, each reason once until a pose is emitted or a
    consistent check sees the track right again.

    Where the tracker's raw poses are wired (optional ``pose`` port, ``/probe/pose/raw``), the raw pose at
    the last consistent check, once ``prior_min_checks`` checks in a row since the last divergence were
    consistent (one consistent check after a wrong re-initialisation proves little), is a *trusted
    prior*: when the frame cannot tell the best pose from its 180-degree twin (the parts that differ are
    under the hand) and that prior is at most ``prior_max_age_s`` old, the one of the two within
    ``prior_max_deg`` of its rotation is taken (a hand-held probe does not turn half a turn about its
    axis in that time); when the frame decides the twin against such a prior, the pose is missing. A
    divergence "the 180-degree twin fits better" drops the prior (the tracked pose it came from was the
    twin).

    **An undecided twin.** When the score and rival rules pass but neither the frame nor a decided prior
    decides the twin, the pose is emitted anyway where no later frame could decide better
    (``emit_undecided`` 'symmetric': a half-turn-symmetric mesh, or a view where the pose and its twin
    render the same; 'always': also where the differing parts are hidden or the votes disagree), if at
    least ``undecided_min_visible`` of the probe's rendered pixels are visible (with most of the probe
    hidden the search also errs about the axis), and flagged: the optional ``twin`` output says, with
    every valid pose, 1 (twin decided) or 0 (undecided: the pose or its 180-degree twin, a mirrored
    ultrasound image plane). The position is right
    either way. A track that started from an undecided pose gives an undecided prior: it keeps later
    re-initialisations on the same twin (continuity) but never makes them decided; the track becomes
    decided (``twin`` 1 at that check) once its raw pose beats its twin in the twin test at
    ``confirm_checks`` consistent checks in a row (the differing parts came into view). A mesh that looks the
    same turned half a turn about its axis (:func:`~mlrecon.track.twin.looks_half_turn_symmetric`,
    measured once at setup and said once in the log) never decides the twin from the camera: its poses
    are all flagged unless a decided prior exists."""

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
    outputs = {
        "pose": OutputPort(Pose, "re-initialised T_C_P (missing if the search failed)"),
        "twin": OutputPort(
            Scalar,
            "with every valid pose: 1 if its 180-degree twin is decided, 0 if not (the pose or its twin)",
        ),
    }
    params = {
        "n_views": Param(int, 500, "view-model viewpoints (shared cache with track.icg)", min=20),
        "n_points": Param(int, 200, "points per view", min=20),
        "n_inplane": Param(int, 12, "in-plane rotations per view", min=1),
        "n_candidates": Param(int, 96, "coarse hypotheses given a quick refinement", min=1),
        "n_refine": Param(int, 4, "hypotheses fully refined and render-scored", min=1),
        "distinct_m": Param(
            float,
            0.01,
            "the fully refined starts skip a candidate within this distance (m) and distinct_deg of one "
            "already taken, up to the search's turns about the probe axis (0: off)",
            min=0.0,
        ),
        "distinct_deg": Param(float, 20.0, "see distinct_m (degrees)", min=0.0),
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
            int,
            12,
            "fewest visible pixels telling the pose from its 180-degree twin (under this many in all: a view "
            "where the twins render the same)",
            min=0,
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
        "twin_voters": Param(
            int, 5, "the twin test runs at this many of the search's best poses; all must agree", min=1
        ),
        "twin_voter_min_pixels": Param(
            int, 10, "a twin vote with fewer differing pixels of its own abstains", min=0
        ),
        "twin_single_min_pixels": Param(
            int,
            20,
            "where only one twin vote counts, it needs this many visible differing pixels",
            min=0,
        ),
        "emit_undecided": Param(
            str,
            "symmetric",
            "emit a pose whose 180-degree twin is undecided, flagged 0 on the twin output: 'symmetric' "
            "where no frame can decide (a half-turn-symmetric mesh, or a view where the twins render the "
            "same), 'always', or 'never'",
            choices=("symmetric", "always", "never"),
        ),
        "min_visible": Param(
            float,
            0.35,
            "a pose whose twin the frame decides is emitted only if this fraction of its rendered pixels is "
            "visible (0: any)",
            min=0.0,
            max=1.0,
        ),
        "agree_below_visible": Param(
            float,
            0.45,
            "a frame-decided pose with under this fraction of its rendered pixels visible is emitted only if "
            "the previous search (within agree_gap_s) agrees with it (0: off)",
            min=0.0,
            max=1.0,
        ),
        "undecided_min_visible": Param(
            float,
            0.5,
            "an undecided pose is emitted only if this fraction of its rendered pixels is visible",
            min=0.0,
            max=1.0,
        ),
        "polish_frames": Param(
            int,
            3,
            "tracking calls with depth and region on the frame polish an accepted pose (0: off; 3 halves "
            "the median re-init error, which the attached surface's memory would otherwise keep)",
            min=0,
        ),
        "polish_min_visible": Param(
            float, 0.4, "polish only where this fraction of the probe's rendered pixels is visible", min=0.0
        ),
        "polish_max_m": Param(
            float, 0.01, "a polish moving the pose farther than this is dropped, m", min=0.0
        ),
        "polish_max_deg": Param(float, 10.0, "... or turning it by more than this, degrees", min=0.0),
        "polish_max_score_drop": Param(
            float,
            0.01,
            "a polished pose whose rendered score is lower than the search's by more than this is dropped",
            min=0.0,
        ),
        "confirm_checks": Param(
            int,
            2,
            "a track started undecided is decided once its raw pose wins the twin test at this many "
            "consistent checks in a row (0: never)",
            min=0,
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
        self.symmetric, geo, col = looks_half_turn_symmetric(self.mesh)
        if self.symmetric:
            name = self.context.setting("probe.mesh") or "(the default mesh)"
            self.context.log(
                f"probe mesh {name} looks the same turned 180 deg about its axis ({100 * geo:.2f} % of its "
                f"surface differs by more than 2 mm, {100 * col:.2f} % in colour): the image's left-right "
                "cannot be told from the camera; colour a marker in the mesh to decide it. Its poses are "
                "emitted with the twin undecided (twin output 0)."
            )
        self.K: np.ndarray | None = None
        self.masks = TimeBuffer(8)
        self.colors = TimeBuffer(16)
        self.depths = TimeBuffer(16)
        self.raws = TimeBuffer(64)
        self.trusted: tuple[int, np.ndarray, bool] | None = None  # (time, raw pose, twin decided)
        self.track_decided = False  # the twin of the last emitted pose (so of the track since) is decided
        self.decided_now = False  # the twin of the pose the last search emitted is decided
        self.consistent_run = 0  # consecutive consistent checks with a valid raw pose since a divergence
        self.last_score = float("nan")
        self.last_result: SearchResult | None = None
        self.last_reason = ""
        self.logged_refusals: set[str] = set()  # refusal reasons logged since the last emitted pose
        self.t_search = 0  # the log time of the check being searched, ns
        self.previous: tuple[int, np.ndarray] | None = None  # the last search's best pose (score passed)
        self._frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = (
            None  # the searched colour, depth, mask
        )
        self.last_polished = False
        self.confirm_run = 0  # consistent checks in a row whose twin test chose the undecided track's pose

    def _prior(self, t: int) -> tuple[np.ndarray, bool] | None:
        """The trusted pose (4, 4) and whether its twin was decided, if it is recent enough at ``t``."""
        age = float(self.pv["prior_max_age_s"])
        if self.trusted is None or age <= 0 or (t - self.trusted[0]) * 1e-9 > age:
            return None
        return self.trusted[1], self.trusted[2]

    def _agree(self, T: np.ndarray, T_prev: np.ndarray) -> bool:
        """Whether two searches' best poses (4, 4) are the same hypothesis: within ``agree_m`` and
        ``agree_deg``."""
        dt, da = pose_difference(T, T_prev)
        return dt <= float(self.pv["agree_m"]) and da <= float(self.pv["agree_deg"])

    def _previous_agrees(self, t: int, T: np.ndarray, prev: tuple[int, np.ndarray] | None) -> bool:
        """Whether the previous search's best pose ``prev`` (its time, (4, 4) pose) is at most
        ``agree_gap_s`` before ``t`` and the same hypothesis as ``T``."""
        gap = float(self.pv["agree_gap_s"])
        if prev is None or gap <= 0 or (t - prev[0]) * 1e-9 > gap:
            return False
        return self._agree(T, prev[1])

    def _confirm(self, t: int, T: np.ndarray) -> bool:
        """Whether a track with an undecided twin is decided at the consistent check ``t``: the twin test
        (:func:`~mlrecon.track.twin.twin_costs`) at its raw pose ``T`` (4, 4) chose it over its twin by
        ``twin_min_margin`` on at least ``twin_min_pixels`` pixels at ``confirm_checks`` checks in a row
        (never for a half-turn-symmetric mesh)."""
        n_checks = int(self.pv["confirm_checks"])
        m, c, d = self.masks.get(t), self.colors.get(t), self.depths.get(t)
        if self.symmetric or n_checks <= 0 or self.K is None:
            return False
        if not isinstance(m, Image) or not isinstance(d, Image):
            return False
        color = c.data if isinstance(c, Image) else None
        own, twin, n = twin_costs(self.mesh, T, T @ FLIP, m.data != 0, d.data, self.K, color)
        won = n >= int(self.pv["twin_min_pixels"]) and twin - own >= float(self.pv["twin_min_margin"])
        self.confirm_run = self.confirm_run + 1 if won else 0
        return self.confirm_run >= n_checks

    def _refuse(self, reason: str, detail: str = "") -> Pose:
        """A missing pose, with the search's reason. The log says each reason once until a pose is emitted
        or the track is seen right again (a probe hidden for a minute would otherwise log three lines a
        second)."""
        self.last_reason = reason
        if reason not in self.logged_refusals:
            self.logged_refusals.add(reason)
            extra = f", {detail}" if detail else ""
            self.context.log(
                f"t={self.t_search * 1e-9:.2f} s: no pose: {REFUSALS.get(reason, reason)} (score "
                f"{self.last_score:.2f}{extra}); not logged again until a pose is emitted or the track is "
                "seen right"
            )
        return Pose.missing()

    def _emit(self, T: np.ndarray, decided: bool, visible: float | None = None) -> Pose:
        """The emitted pose: ``T`` polished on its frame (:func:`~mlrecon.track.global_search.polish`)
        where ``polish_frames`` > 0, the frame has colour and at least ``polish_min_visible`` of the
        probe is visible, and the polished pose's rendered score is at most ``polish_max_score_drop``
        under ``T``'s (the region term dragged by the hand lowers it: on the development scans the two
        polishes that turned a pose 5-9 degrees away from the truth lost 0.03-0.06). ``visible``: ``T``'s
        visible fraction on this frame where the search has it already (:func:`visible_fraction`)."""
        self.decided_now = decided
        self.logged_refusals.clear()
        n = int(self.pv["polish_frames"])
        self.last_polished = False
        if n > 0 and self._frame is not None and self.K is not None:
            color, depth, mask = self._frame
            if visible is None:
                visible = visible_fraction(self.mesh, T, depth, self.K)
            if visible >= float(self.pv["polish_min_visible"]):
                X, moved = polish(
                    self.vm,
                    self.K,
                    T,
                    color,
                    depth,
                    frames=n,
                    max_m=float(self.pv["polish_max_m"]),
                    max_deg=float(self.pv["polish_max_deg"]),
                )
                if moved:
                    s0 = render_score(self.mesh, T, mask, depth, self.K, color=color)[0]
                    s1 = render_score(self.mesh, X, mask, depth, self.K, color=color)[0]
                    if s1 >= s0 - float(self.pv["polish_max_score_drop"]):
                        T, self.last_polished = X, True
        return Pose(T)

    def search(self, t: int) -> Pose:
        self.t_search = t
        self.last_score = float("nan")
        m, c, d = self.masks.get(t), self.colors.get(t), self.depths.get(t)
        if self.K is None or not isinstance(m, Image) or not isinstance(d, Image):
            return Pose.missing()
        self._frame = None
        d64 = np.asarray(d.data, np.float64)
        if isinstance(c, Image):
            self._frame = (c.data, d64, np.asarray(m.data) != 0)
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
            distinct_m=float(self.pv["distinct_m"]),
            distinct_deg=float(self.pv["distinct_deg"]),
            d_min=float(self.pv["d_min"]),
            d_max=float(self.pv["d_max"]),
            axis_shifts=tuple(float(a) for a in self.pv["axis_shifts"]),
            occluded_cost=float(self.pv["occluded_cost"]),
            occluded_contour=True,
            refine_region=bool(self.pv["refine_region"]),
            twin_check=not self.symmetric,
            twin_voters=int(self.pv["twin_voters"]),
            vote_m=float(self.pv["rival_m"]),
            vote_deg=float(self.pv["rival_deg"]),
        )
        self.last_score = res.score
        self.last_result = res
        self.last_reason = "accepted"
        if res.T is None or res.score < float(self.pv["min_score"]):
            self.previous = None
            return self._refuse("no search" if res.T is None else "score")
        prev, self.previous = self.previous, (t, res.T)
        rival = res.rival_score  # a result without its refined poses keeps the search's own rival
        if res.tried:
            rival = rival_score(res.T, res.tried, float(self.pv["rival_m"]), float(self.pv["rival_deg"]))
        if res.score - rival < float(self.pv["min_margin"]):
            if not self._previous_agrees(t, res.T, prev):
                return self._refuse("rival")
            self.last_reason = "rival, but the previous search agrees"
        T = res.T
        prior = self._prior(t)
        keep = None if prior is None else twin_by_prior(T, prior[0], float(self.pv["prior_max_deg"]))
        prior_decided = prior is not None and prior[1]
        min_margin, min_px = float(self.pv["twin_min_margin"]), int(self.pv["twin_min_pixels"])
        voter_px = int(self.pv["twin_voter_min_pixels"])
        single_px = int(self.pv["twin_single_min_pixels"])
        if not self.symmetric and twin_decided(res, min_margin, min_px, voter_px, single_px):
            if keep is False and prior_decided:
                return self._refuse("twin against the prior")
            floor, confirm_below = float(self.pv["min_visible"]), float(self.pv["agree_below_visible"])
            vis: float | None = None
            if floor > 0 or confirm_below > 0:
                vis = visible_fraction(self.mesh, T, d64, self.K)
                if vis < floor:
                    return self._refuse("probe mostly hidden", f"{100 * vis:.0f} % visible")
                if vis < confirm_below and not self._previous_agrees(t, T, prev):
                    # With most of the probe under the hand, consecutive searches land in different
                    # basins (a quarter turn, 120 deg) that outscore their rivals by a margin: one frame
                    # is not evidence enough, two that agree are.
                    return self._refuse("half hidden, not confirmed", f"{100 * vis:.0f} % visible")
            return self._emit(T, True, vis)
        if keep is None:
            mode = str(self.pv["emit_undecided"])
            same_view = res.twin_pixels[0] < min_px  # none of the parts that differ faces the camera
            if mode == "never" or (mode == "symmetric" and not (self.symmetric or same_view)):
                return self._refuse("twin undecided")
            vis = visible_fraction(self.mesh, T, d64, self.K)
            if vis < float(self.pv["undecided_min_visible"]):
                return self._refuse("twin undecided, probe mostly hidden")
            self.last_reason = "twin undecided: emitted, flagged"
            self.context.log(
                f"t={t * 1e-9:.2f} s: pose emitted with its 180-degree twin undecided (twin 0; score "
                f"{res.score:.2f}, {100 * vis:.0f} % visible): it may be half a turn off about the probe axis"
            )
            return self._emit(T, False, vis)
        if not keep:
            T = T @ FLIP
            score = render_score(
                self.mesh,
                T,
                m.data != 0,
                d64,
                self.K,
                color=c.data if isinstance(c, Image) else None,
            )[0]
            if score < float(self.pv["min_score"]):
                self.last_score = score
                return self._refuse("twin by the prior scores low")
        if not prior_decided:
            self.last_reason = "twin by an undecided prior: kept on the track's twin, flagged"
            return self._emit(T, False)
        self.last_reason = "twin by the prior"
        return self._emit(T, True)

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        t = log_time_ns
        if port == "calibration":
            self.K = np.asarray(payload.K, float)
            return []
        if port == "divergence":
            if not payload.diverged:
                raw = self.raws.get(t)
                out: list[Out] = []
                if payload.valid and isinstance(raw, Pose) and raw.valid:
                    self.consistent_run += 1
                    self.logged_refusals.clear()  # tracking is back (perhaps without us): log anew
                    if not self.track_decided and self._confirm(t, np.asarray(raw.T, float)):
                        self.track_decided = True
                        self.context.log(f"t={t * 1e-9:.2f} s: the track's 180-degree twin is decided now")
                        out.append(Out("twin", t, Scalar(1.0, "twin_decided")))
                    if self.consistent_run >= int(self.pv["prior_min_checks"]):
                        self.trusted = (t, np.asarray(raw.T, float), self.track_decided)
                return out
            self.consistent_run = 0
            self.confirm_run = 0
            if payload.reason == TWIN_REASON:
                self.trusted = None  # the pose it came from was the twin
            pose = self.search(t)
            if not pose.valid:
                return [Out("pose", t, pose)]
            self.track_decided = self.decided_now
            flag = Scalar(1.0 if self.decided_now else 0.0, "twin_decided")
            return [Out("pose", t, pose), Out("twin", t, flag)]
        {"mask": self.masks, "color": self.colors, "depth": self.depths, "pose": self.raws}[port].put(
            t, payload
        )
        return []
