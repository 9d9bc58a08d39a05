"""A CPU tracker after Stoiber et al.'s ICG (Iterative Corresponding Geometry, CVPR 2022).

Per frame, starting from the previous pose, ``n_passes`` correspondence passes are run. Each pass picks the
precomputed sparse view closest to the current viewing direction (:mod:`mlrecon.track.view_model`), builds
correspondences, and takes ``n_iterations`` damped Gauss-Newton steps on SE(3):

* depth term: each model surface point ``p`` (camera frame, normal ``n``) is projected into the measured
  depth image; the measured point ``q`` under it gives the point-to-plane residual ``n . (p - q)``.
  Points whose measured depth is in front of the model by more than ``occlusion_m`` are occluded (the hand,
  the phantom) and dropped; correspondences farther than the pass's radius are rejected.
* region term: along the projected silhouette normal of each contour point, ``2 * line_half + 1`` pixels
  are read at the pass's scale and classified with foreground / background colour histograms; the
  silhouette's position along the line is the mean of the discrete contour-location posterior (smoothed
  step functions as in Stoiber's SRT3D), its variance the residual's variance. The residual is the
  projected contour point's offset from that mean, in pixels.

The step is ``delta = -(J^T W J + Lambda)^-1 J^T W r`` with a Tikhonov damping ``Lambda``, as a left twist
in the camera frame, ``T <- exp(delta) T``; or (``centred_step``, and always with the motion filter) a
twist ``d`` about the model's bounding-box centre in model axes, so that a rotation of the probe about its
own axis is one coordinate, not a rotation about the camera's origin with a 0.6 m lever arm:
``d = -(J^T W J + Lambda + P)^-1 (J^T W r + P e)``, with the information ``P`` of the predicted pose and
``e`` the deviation from it, ``T <- T Tc exp(d) Tc^-1``.

Motion filter (``motion_filter``): a constant-velocity Kalman filter over the pose and its velocity (both
as twists about the model centre, model axes). The prediction ``T_prev (+) v dt`` starts the frame and is
a prior whose information is the inverse of the predicted pose covariance; the data's information is the
final Gauss-Newton Hessian ``J^T W J`` (scaled by ``data_information_scale``: the points' errors are not
independent). Directions the data pins down follow the data; a direction it hardly constrains (the
probe's long axis when a hand hides most of the probe) follows the predicted motion instead of drifting.

Colour histograms are updated after every frame with a learning rate. The tracker reports the track as
lost (``valid`` false) when too few of the surface points that can be checked (a measurement under them
and no occluder in front) find a depth correspondence near the final pose, or when too few of all of the
view's points do (the probe covered completely, or out of view).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mlrecon.geometry.transforms import se3_exp, skew, so3_log
from mlrecon.track.attached import AttachedConfig, AttachedSurface
from mlrecon.track.projection import depth_under, project, splat_depth
from mlrecon.track.view_model import ViewModel


@dataclasses.dataclass
class ICGConfig:
    """Tracker settings (SI units; pixel quantities in pixels).

    ``tikhonov_rot`` (1/rad^2) and ``tikhonov_trans`` (1/m^2) damp the step as a left twist in the camera
    frame (a rotation about the camera's origin); with ``centred_step`` (implied by ``motion_filter``) the
    step is a twist about the model centre in model axes, damped by ``centred_tikhonov_*``. The
    motion filter (off here, on in ``track.icg``): ``accel_sigma_rot`` (rad/s^2) and ``accel_sigma_trans``
    (m/s^2) are the standard deviation of the acceleration of the constant-velocity model (the velocity
    changes by about ``accel_sigma * dt`` between frames), ``pose_sigma_*`` (rad, m per frame) an extra
    random walk of the pose, ``velocity_sigma_*`` (rad/s, m/s) the uncertainty of the
    velocity after a reset, ``data_information_scale`` the factor on the data's Gauss-Newton information.
    A manoeuvre (``manoeuvre_gate_m`` > 0): when a frame's pose lands more than that far from the
    prediction, the frame is tracked again from there with ``manoeuvre_accel_sigma_trans`` in place of
    ``accel_sigma_trans``, and the velocity follows with that gain: a tight filter holds still scanning
    steady, and at the turn of a quick jerk (10-20 m/s^2) it let the velocity lag for several frames.

    Attached surface (``attached``, :mod:`mlrecon.track.attached`): its points have depth noise
    ``attached_sigma_m``; a frame teaches it when at least ``attached_learn_fraction`` of the checkable
    probe points have support and the rotation std that the probe's own evidence gives in that frame is
    under ``attached_learn_sigma_rot`` (rad); ``attached_stride`` is the pixel step of that learning;
    :meth:`ICGTracker.reset` with a depth frame seeds it from that frame at every pixel with
    ``attached_seed_votes`` votes (0: no seeding), after forgetting what the previous track learnt;
    ``attached_conflict_sigmas`` / ``attached_conflict_frames`` forget the surface when the probe's own
    evidence keeps disagreeing with it (:meth:`ICGTracker._check_conflict`; 0: never);
    ``attached_half_life_s`` is how fast the surface forgets while it learns (a longer memory averages the
    small pose errors of many frames out instead of following them: with 0.5 s the hand model followed
    the pose and the turn about the probe axis drifted by 3-7 degrees over 20 s scans with most of the
    probe under the hand; a much longer one keeps a re-initialised pose's error as long).
    ``region_robust_c``: each correspondence line's weight is divided by ``1 + (z / c)^2`` (a Cauchy
    kernel), z its residual in units of its own standard deviation, re-weighted at every Gauss-Newton
    iteration (0: off). A line whose posterior latched onto the outline of the hand around the probe
    rather than the probe's own edge sits several deviations off, and without the kernel a few such
    lines on one side turn the pose frame after frame.
    ``drop_occluded_lines``: the region term drops the
    correspondence lines that cross a surface nearer than the probe (a finger over its edge) within
    ``occluder_reach_px`` pixels of the contour point (the probe's depth there: its sparse surface points,
    each filling a square of ``splat_radius_px``).
    """

    n_passes: int = 4
    n_iterations: int = 2
    depth_radii_m: tuple[float, ...] = (0.03, 0.015, 0.008, 0.005)
    region_scales_px: tuple[float, ...] = (4.0, 2.0, 1.0, 1.0)
    line_half: int = 8
    depth_sigma_m: float = 0.002
    region_sigma_min_px: float = 1.0
    region_weight: float = 0.2
    region_robust_c: float = 0.0
    use_region: bool = True
    occlusion_m: float = 0.004
    tikhonov_rot: float = 10.0
    tikhonov_trans: float = 1.0e3
    centred_step: bool = False
    centred_tikhonov_rot: float = 100.0
    centred_tikhonov_trans: float = 1.0e3
    motion_filter: bool = False
    accel_sigma_rot: float = 17.5
    accel_sigma_trans: float = 1.0
    manoeuvre_gate_m: float = 0.0
    manoeuvre_accel_sigma_trans: float = 5.0
    pose_sigma_rot: float = 0.003
    pose_sigma_trans: float = 0.0005
    velocity_sigma_rot: float = 2.0
    velocity_sigma_trans: float = 0.1
    data_information_scale: float = 1.0
    attached: bool = False
    attached_sigma_m: float = 0.004
    attached_learn_fraction: float = 0.6
    attached_learn_sigma_rot: float = 0.07
    attached_settle_s: float = 0.0
    attached_stride: int = 3
    attached_seed_votes: float = 8.0
    attached_half_life_s: float = 2.0
    attached_conflict_sigmas: float = 2.0
    attached_conflict_frames: int = 15
    drop_occluded_lines: bool = True
    occluder_reach_px: float = 2.0
    splat_radius_px: int = 5
    hist_bits: int = 4
    hist_learning_rate: float = 0.2
    min_valid_fraction: float = 0.3
    min_valid_points: int = 15
    min_support_fraction: float = 0.0
    valid_radius_m: float = 0.01


@dataclasses.dataclass
class TrackResult:
    """One frame's outcome: pose ``T`` (4, 4) T_C_M, ``valid``, and diagnostics."""

    T: np.ndarray
    valid: bool
    valid_fraction: float
    occluded_fraction: float
    n_depth: int
    n_region: int
    rotation_sigma: float = float("nan")
    probe_rotation_sigma: float = float("nan")


def depth_correspondences(
    p: np.ndarray,
    n: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    radius: float,
    occlusion: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Measured points under the projected model points.

    Parameters
    ----------
    p, n : ndarray
        (N, 3) model surface points and normals in the camera frame, metres.
    depth : ndarray
        (H, W) depth, metres, 0 = no data.
    K : ndarray
        (3, 3) intrinsics.
    radius : float
        Largest accepted point-to-plane distance, metres.
    occlusion : float
        A measurement nearer than the model point by more than this (metres) is an occluder.

    Returns
    -------
    q : ndarray
        (N, 3) measured points (undefined where not ``ok``).
    ok : ndarray
        (N,) bool, usable correspondences.
    occluded : ndarray
        (N,) bool, points hidden behind a nearer measurement.
    seen : ndarray
        (N,) bool, points that project into the image onto a measurement.
    """
    ui, vi, zm, inside = depth_under(p, depth, K)
    q = np.zeros((len(p), 3))
    seen = inside & (zm > 0)
    q[:, 0] = (ui - K[0, 2]) / K[0, 0] * zm
    q[:, 1] = (vi - K[1, 2]) / K[1, 1] * zm
    q[:, 2] = zm
    occluded = seen & (zm < p[:, 2] - occlusion)
    dist = np.abs(np.sum(n * (p - q), axis=1))
    ok = seen & ~occluded & (dist <= radius)
    return q, ok, occluded, seen


def depth_system(
    p: np.ndarray, n: np.ndarray, q: np.ndarray, sigma: float, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton normal equations of point-to-plane residuals ``r = n . (p - q)``, each weighted by
    ``weights`` (N,) (default 1) over ``sigma**2``.

    For the left perturbation ``p <- p + rho + omega x p`` (with ``n`` rotating along), ``dr/drho = n`` and
    ``dr/domega = q x n``.

    Returns
    -------
    H : ndarray
        (6, 6) ``sum J^T J / sigma^2``.
    g : ndarray
        (6,) ``sum J^T r / sigma^2``.
    """
    r = np.sum(n * (p - q), axis=1)
    J = np.hstack([n, np.cross(q, n)])
    w = np.full(len(p), 1.0 / sigma**2) if weights is None else np.asarray(weights, float) / sigma**2
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r


def projection_jacobian(K: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 2, 6) derivative of the pixel projection of camera points (N, 3) w.r.t. the left twist."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    Jp = np.zeros((len(p), 2, 3))
    Jp[:, 0, 0] = fx / z
    Jp[:, 0, 2] = -fx * x / z**2
    Jp[:, 1, 1] = fy / z
    Jp[:, 1, 2] = -fy * y / z**2
    Jxi = np.concatenate([np.broadcast_to(np.eye(3), (len(p), 3, 3)), -skew(p)], axis=2)  # (N, 3, 6)
    return Jp @ Jxi


class ColorHistograms:
    """Foreground / background colour histograms over quantised RGB (``bits`` bits per channel)."""

    def __init__(self, bits: int = 4) -> None:
        self.bits = bits
        nb = 1 << (3 * bits)
        self.fg = np.full(nb, 1.0 / nb)
        self.bg = np.full(nb, 1.0 / nb)
        self.initialized = False

    def bins(self, rgb: np.ndarray) -> np.ndarray:
        """(..., 3) uint8 -> (...,) bin index."""
        s = 8 - self.bits
        c = rgb.astype(np.int64) >> s
        return (c[..., 0] << (2 * self.bits)) | (c[..., 1] << self.bits) | c[..., 2]

    def update(self, fg_rgb: np.ndarray, bg_rgb: np.ndarray, rate: float) -> None:
        """Blend in histograms of (N, 3) foreground and (M, 3) background colours; rate 1 replaces."""
        nb = self.fg.size
        for attr, px in (("fg", fg_rgb), ("bg", bg_rgb)):
            if len(px) == 0:
                continue
            h = np.bincount(self.bins(px), minlength=nb).astype(np.float64) + 0.5
            h /= h.sum()
            cur = getattr(self, attr)
            setattr(self, attr, h if not self.initialized else (1 - rate) * cur + rate * h)
        self.initialized = True

    def p_foreground(self, rgb: np.ndarray) -> np.ndarray:
        """Per-pixel posterior ``h_f / (h_f + h_b)`` of (..., 3) uint8 colours."""
        b = self.bins(rgb)
        f, g = self.fg[b], self.bg[b]
        return f / (f + g)


def region_weights(r: np.ndarray, w: np.ndarray, weight: float, c: float) -> np.ndarray:
    """Robust weights of region-term lines.

    Parameters
    ----------
    r : ndarray
        (N,) residuals, pixels: each projected contour point's offset from its line's posterior mean.
    w : ndarray
        (N,) the lines' weights, ``weight / var`` (var the posterior's variance, pixels^2).
    weight : float
        The region term's weight (``ICGConfig.region_weight``).
    c : float
        Cauchy kernel width in standard deviations; 0 returns ``w`` unchanged.

    Returns
    -------
    ndarray
        (N,) ``w / (1 + (z / c)^2)`` with ``z = r / sqrt(var)``.
    """
    if c <= 0:
        return w
    z = r * np.sqrt(w / weight)
    return w / (1.0 + (z / c) ** 2)


def line_pixels(
    centers: np.ndarray, normals2: np.ndarray, half: int, scale: float, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of correspondence lines: (N, 2*half+1) column, row (clipped into the image) and whether the
    sample lies within the image, for line centres and unit normals (N, 2) (pixels), samples ``scale``
    pixels apart, in an image of ``shape`` (H, W)."""
    H, W = shape
    s = np.arange(-half, half + 1, dtype=np.float64) * scale
    pts = centers[:, None, :] + s[None, :, None] * normals2[:, None, :]
    ui = np.rint(pts[..., 0]).astype(np.int64)
    vi = np.rint(pts[..., 1]).astype(np.int64)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    return np.clip(ui, 0, W - 1), np.clip(vi, 0, H - 1), inside


def sample_lines(
    color: np.ndarray, centers: np.ndarray, normals2: np.ndarray, half: int, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Colours along correspondence lines.

    Parameters
    ----------
    color : ndarray
        (H, W, 3) uint8.
    centers, normals2 : ndarray
        (N, 2) line centres (u, v) and unit outward normals, pixels.
    half : int
        Samples each side of the centre.
    scale : float
        Spacing of samples, pixels.

    Returns
    -------
    rgb : ndarray
        (N, 2*half+1, 3) uint8 colours (zeros outside the image).
    inside : ndarray
        (N, 2*half+1) bool, sample within the image.
    """
    ui, vi, inside = line_pixels(centers, normals2, half, scale, color.shape[:2])
    rgb = color[vi, ui]
    rgb[~inside] = 0
    return rgb, inside


def contour_posterior(pf: np.ndarray, scale: float, slope_px: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (pixels) of the contour position along each line.

    Parameters
    ----------
    pf : ndarray
        (N, L) foreground probability of the line samples (inside = negative offsets).
    scale : float
        Sample spacing, pixels.
    slope_px : float
        Width of the smoothed step functions, pixels.

    Returns
    -------
    mean, var : ndarray
        (N,) offset of the most probable contour position from the line centre (positive = outwards), and
        its variance, pixels and pixels squared.
    """
    N, L = pf.shape
    half = L // 2
    s = (np.arange(L) - half) * scale  # sample offsets
    d = (np.arange(-half + 0.5, half, 1.0)) * scale  # candidate contour positions between samples
    x = s[None, :] - d[:, None]  # (D, L)
    hf = 0.5 - 0.45 * np.tanh(x / (2 * slope_px))
    hb = 1.0 - hf
    pfc = np.clip(pf, 1e-4, 1 - 1e-4)
    # log p(d) = sum_j log(hf(s_j - d) pf_j + hb(s_j - d) (1 - pf_j))
    lp = np.log(hf[None] * pfc[:, None, :] + hb[None] * (1 - pfc[:, None, :])).sum(axis=2)  # (N, D)
    lp -= lp.max(axis=1, keepdims=True)
    p = np.exp(lp)
    p /= p.sum(axis=1, keepdims=True)
    mean = p @ d
    var = p @ (d**2) - mean**2
    return mean, var


def centred_adjoint(T: np.ndarray, center_m: np.ndarray) -> np.ndarray:
    """Map a twist about a model point to the equivalent left twist in the camera frame.

    Parameters
    ----------
    T : ndarray
        (4, 4) T_C_M.
    center_m : ndarray
        (3,) pivot in the model frame, metres.

    Returns
    -------
    ndarray
        (6, 6) ``A`` with ``exp(A d) T = T Tc exp(d) Tc^-1`` for twists ``d = (rho, omega)`` in model axes
        about ``center_m`` (``Tc`` the shift by ``center_m``): the adjoint of ``T Tc``.
    """
    R = T[:3, :3]
    c = R @ center_m + T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = skew(c) @ R
    A[3:, 3:] = R
    return A


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector of one rotation matrix (3, 3), radians: the closed form from the trace and the
    skew part (a few microseconds; :func:`so3_log` near a half turn)."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if c > 1.0 - 1e-12:
        return v
    if c < -0.99:
        return np.asarray(so3_log(R), float)
    th = float(np.arccos(c))
    return v * (th / np.sin(th))


def centred_deviation(T: np.ndarray, T_ref: np.ndarray, center_m: np.ndarray) -> np.ndarray:
    """(6,) deviation of pose ``T`` from ``T_ref`` (both (4, 4) T_C_M): the shift of the model point
    ``center_m`` (metres) and the rotation vector (radians), both in ``T_ref``'s model axes."""
    Rr = T_ref[:3, :3]
    dc = Rr.T @ ((T[:3, :3] - Rr) @ center_m + T[:3, 3] - T_ref[:3, 3])
    return np.concatenate([dc, _rotation_vector(Rr.T @ T[:3, :3])])


def centred_step(T: np.ndarray, d: np.ndarray, center_m: np.ndarray) -> np.ndarray:
    """(4, 4) ``T Tc exp(d) Tc^-1``: pose ``T`` moved by the twist ``d`` (6,) about ``center_m``."""
    return se3_exp(centred_adjoint(T, center_m) @ d) @ T


class ICGTracker:
    """Frame-to-frame tracker of one rigid object in RGB-D frames.

    Parameters
    ----------
    view_model : ViewModel
        The object's sparse views (model frame).
    K : ndarray
        (3, 3) camera intrinsics.
    config : ICGConfig, optional
    """

    def __init__(self, view_model: ViewModel, K: np.ndarray, config: ICGConfig | None = None) -> None:
        self.vm = view_model
        self.K = np.asarray(K, float)
        self.cfg = config or ICGConfig()
        self.hist = ColorHistograms(self.cfg.hist_bits)
        self.T: np.ndarray | None = None
        self.velocity = np.zeros(6)
        self.P = self._initial_covariance()
        self.since_reset_s = 0.0
        self.conflict: list[np.ndarray] = []  # whitened probe-only offsets of the last frames
        self.attached_conflicts = 0  # times the attached surface was forgotten for disagreeing
        self.manoeuvres = 0  # frames tracked again with the motion filter loosened (manoeuvre_gate_m)
        self.attached: AttachedSurface | None = None
        if self.cfg.attached:
            sp = view_model.surface_points.reshape(-1, 3)
            self.attached = AttachedSurface(
                sp[:: max(len(sp) // 20000, 1)],
                AttachedConfig(stride=self.cfg.attached_stride, half_life_s=self.cfg.attached_half_life_s),
            )

    def _initial_covariance(self) -> np.ndarray:
        """(12, 12) covariance of the filter state (pose deviation, velocity) after a reset."""
        c = self.cfg
        sp = [c.pose_sigma_trans] * 3 + [c.pose_sigma_rot] * 3
        sv = [c.velocity_sigma_trans] * 3 + [c.velocity_sigma_rot] * 3
        return np.diag(np.square(sp + sv))

    def forget_motion(self) -> None:
        """Drop the velocity estimate (after a rejected frame or a gap): the next frame predicts no motion."""
        self.velocity = np.zeros(6)
        self.P = self._initial_covariance()

    @property
    def tracking(self) -> bool:
        return self.T is not None

    def reset(
        self, T_C_M: np.ndarray, color: np.ndarray | None = None, depth: np.ndarray | None = None
    ) -> None:
        """Start tracking from ``T_C_M`` (4, 4), with no motion; with ``color`` (H, W, 3) the histograms
        are rebuilt; with ``depth`` (H, W) the attached surface learns this frame at once
        (``attached_seed_votes``): with the hand over most of the probe the first frames after a
        re-initialisation are the ones that need it, and the usual learning gate would wait for them."""
        self.T = np.asarray(T_C_M, float).copy()
        self.since_reset_s = 0.0
        self.forget_motion()
        if color is not None:
            self.hist = ColorHistograms(self.cfg.hist_bits)
            self._update_histograms(color, rate=1.0)
        self.conflict = []
        if self.attached is not None:
            self.attached.clear()  # what was learnt along the previous track may have been learnt wrong
            if depth is not None and self.cfg.attached_seed_votes > 0:
                self.attached.update(self.T, np.asarray(depth), self.K, 0.0, self.cfg.attached_seed_votes, 1)

    def lose(self) -> None:
        """Stop tracking (wait for a re-initialisation)."""
        self.T = None

    def _view_points(self, T: np.ndarray) -> tuple[np.ndarray, ...]:
        i = self.vm.closest_view(T)
        R, t = T[:3, :3], T[:3, 3]
        return (
            self.vm.surface_points[i] @ R.T + t,
            self.vm.surface_normals[i] @ R.T,
            self.vm.contour_points[i] @ R.T + t,
            self.vm.contour_normals[i] @ R.T,
        )

    def _contour_lines(self, cp: np.ndarray, cn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Projected contour centres (N, 2), unit image normals (N, 2) and a validity mask (N,)."""
        ok = (cp[:, 2] > 1e-3) & (cp[:, 2] + 0.001 * cn[:, 2] > 1e-3)
        c = np.zeros((len(cp), 2))
        e = np.zeros((len(cp), 2))
        c[ok] = project(self.K, cp[ok])
        e[ok] = project(self.K, cp[ok] + 0.001 * cn[ok]) - c[ok]
        nrm = np.linalg.norm(e, axis=1)
        ok &= nrm > 1e-9
        e[ok] /= nrm[ok, None]
        return c, e, ok

    def _update_histograms(self, color: np.ndarray, rate: float) -> None:
        """Blend in the colours inside (foreground) and outside (background) the contour lines at the
        current pose."""
        assert self.T is not None
        _, _, cp, cn = self._view_points(self.T)
        c, e, ok = self._contour_lines(cp, cn)
        if not np.any(ok):
            return
        half = self.cfg.line_half
        rgb, inside = sample_lines(color, c[ok], e[ok], half, 1.0)
        fg = rgb[:, : half - 1][inside[:, : half - 1]]
        bg = rgb[:, half + 2 :][inside[:, half + 2 :]]
        self.hist.update(fg, bg, rate)

    def _region_system(
        self,
        color: np.ndarray,
        cp: np.ndarray,
        cn: np.ndarray,
        scale: float,
        depth: np.ndarray | None = None,
        surface: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Correspondence lines of one pass: centres, normals, mean, variance, validity, count. With
        ``depth``, contour points behind a nearer measurement give no line; with ``surface`` too (the view's
        surface points (N, 3) in the camera frame), lines with a sample on a surface nearer than the probe
        there are dropped (``drop_occluded_lines``, :meth:`_lines_over_occluders`)."""
        c, e, ok = self._contour_lines(cp, cn)
        H, W = color.shape[:2]
        ok &= (c[:, 0] >= 0) & (c[:, 0] < W) & (c[:, 1] >= 0) & (c[:, 1] < H)
        if depth is not None:
            # occlusion handling: a contour point behind a nearer measurement (the hand) gives no line
            _, _, occ, _ = depth_correspondences(cp, cn, depth, self.K, np.inf, self.cfg.occlusion_m)
            ok &= ~occ
        mean = np.zeros(len(cp))
        var = np.ones(len(cp))
        if np.any(ok):
            rgb, inside = sample_lines(color, c[ok], e[ok], self.cfg.line_half, scale)
            pf = self.hist.p_foreground(rgb)
            pf[~inside] = 0.5
            m, v = contour_posterior(pf, scale)
            # lines with a flat posterior carry no information
            informative = v < (0.25 * (self.cfg.line_half * scale) ** 2)
            if depth is not None and surface is not None and self.cfg.drop_occluded_lines:
                informative &= ~self._lines_over_occluders(c[ok], e[ok], scale, depth, surface)
            mean[ok], var[ok] = m, v
            idx = np.flatnonzero(ok)
            ok[idx[~informative]] = False
        return c, e, mean, var, ok, int(np.sum(ok))

    def _lines_over_occluders(
        self,
        centers: np.ndarray,
        normals2: np.ndarray,
        scale: float,
        depth: np.ndarray,
        surface: np.ndarray,
    ) -> np.ndarray:
        """(N,) bool: correspondence lines with a sample on a surface nearer than the probe there (a finger
        over the probe's edge). Such a sample is neither probe nor background, and counted as background
        it pulls the contour inwards, on the hand's side only: the pose turns about the probe's axis. The
        probe's own depth along the line comes from the view's surface points (N, 3, camera frame)
        splatted into a coarse depth image."""
        ui, vi, inside = line_pixels(centers, normals2, self.cfg.line_half, scale, depth.shape)
        z_model, (r0, c0) = splat_depth(surface, self.K, depth.shape, self.cfg.splat_radius_px)
        rr, cc = vi - r0, ui - c0
        within = inside & (rr >= 0) & (rr < z_model.shape[0]) & (cc >= 0) & (cc < z_model.shape[1])
        # only where the probe is: a nearer surface beyond its silhouette is background, rightly
        z_ref = np.full(ui.shape, -np.inf)
        zm = z_model[rr[within], cc[within]]
        z_ref[within] = np.where(np.isfinite(zm), zm, -np.inf)
        z = depth[vi, ui]
        # only an occluder near the contour point moves the contour's estimate much: farther out on a long
        # line (the coarse passes) it would drop nearly every line of a probe that the hand half covers
        half = self.cfg.line_half
        near = np.abs(np.arange(-half, half + 1) * scale) <= self.cfg.occluder_reach_px
        return np.any(near & (z > 0) & (z < z_ref - self.cfg.occlusion_m), axis=1)

    def _attached_correspondences(
        self,
        attached: tuple[np.ndarray, np.ndarray, np.ndarray],
        T: np.ndarray,
        depth: np.ndarray,
        radius: float,
    ) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray, np.ndarray]:
        """Depth correspondences at pose ``T`` of the attached surface (``AttachedSurface.points()``):
        (points, normals) in the model frame (M, 3) each, the measured camera-frame points (M, 3) and the
        points' weights (M,)."""
        pm, nm, w = attached
        empty = np.zeros((0, 3))
        if len(pm) == 0:
            return (empty, empty), empty, np.zeros(0)
        R, t = T[:3, :3], T[:3, 3]
        pc, nc = pm @ R.T + t, nm @ R.T
        facing = np.sum(nc * pc, axis=1) < 0.0
        q, ok, _, _ = depth_correspondences(pc, nc, depth, self.K, radius, self.cfg.occlusion_m)
        ok &= facing
        return (pm[ok], nm[ok]), q[ok], w[ok]

    def _predict(
        self, dt: float, accel_sigma_trans: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Constant-velocity prediction over ``dt`` seconds: pose (4, 4), its information (6, 6) and the
        predicted state covariance (12, 12); ``accel_sigma_trans`` (m/s^2) in place of the configured one."""
        assert self.T is not None
        c = self.cfg
        a_t = c.accel_sigma_trans if accel_sigma_trans is None else float(accel_sigma_trans)
        F = np.eye(12)
        F[:6, 6:] = dt * np.eye(6)
        q_pose = [c.pose_sigma_trans**2] * 3 + [c.pose_sigma_rot**2] * 3
        q_vel = [(a_t * dt) ** 2] * 3 + [(c.accel_sigma_rot * dt) ** 2] * 3
        P = F @ self.P @ F.T + np.diag(q_pose + q_vel)
        T_pred = centred_step(self.T, self.velocity * dt, self.vm.center)
        return T_pred, np.linalg.inv(P[:6, :6]), P

    def _correct(
        self, T: np.ndarray, T_pred: np.ndarray, P_pred: np.ndarray, H_data: np.ndarray, dt: float
    ) -> None:
        """Kalman update of the velocity and the covariance from the frame's pose ``T`` and the data's
        information ``H_data`` (6, 6) on the pose."""
        e = centred_deviation(T, T_pred, self.vm.center)
        Ppp = P_pred[:6, :6]
        # the measurement informs the pose only: the velocity follows through its correlation with the pose
        v = self.velocity + P_pred[6:, :6] @ np.linalg.solve(Ppp, e)
        info = np.linalg.inv(P_pred)
        info[:6, :6] += self.cfg.data_information_scale * H_data
        self.P = np.linalg.inv(info)
        self.P = 0.5 * (self.P + self.P.T)
        self.velocity = v

    def _passes(
        self,
        T: np.ndarray,
        T_pred: np.ndarray,
        prior: np.ndarray,
        color: np.ndarray,
        depth: np.ndarray,
        use_region: bool,
        lam: np.ndarray,
        centred: bool,
        attached_pts: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]:
        """The frame's correspondence passes from pose ``T`` (4, 4), each with its Gauss-Newton iterations,
        the step damped by ``lam`` (6, 6) and, in the motion filter, pulled towards ``T_pred`` with the
        information ``prior`` (6, 6). Returns the pose, the data's information and the probe's own
        (6, 6, twists about the model centre; zeros without ``centred``), the offset to where the probe's
        own evidence alone would put the pose (6,), and the last pass's depth and region counts."""
        cfg = self.cfg
        c_m = self.vm.center
        n_d = n_r = 0
        H_data = np.zeros((6, 6))
        H_probe_c = np.zeros((6, 6))
        probe_offset = np.zeros(6)
        for k in range(cfg.n_passes):
            radius = cfg.depth_radii_m[min(k, len(cfg.depth_radii_m) - 1)]
            scale = cfg.region_scales_px[min(k, len(cfg.region_scales_px) - 1)]
            sp, sn, cp, cn = self._view_points(T)
            q, ok, _, _ = depth_correspondences(sp, sn, depth, self.K, radius, cfg.occlusion_m)
            n_d = int(np.sum(ok))
            if use_region:
                c0, e0, mu, var, rok, n_r = self._region_system(color, cp, cn, scale, depth, sp)
            # model points in the model frame of this pass's view, kept fixed across the iterations
            Tinv_R, Tinv_t = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
            sp_m, sn_m = sp[ok] @ Tinv_R.T + Tinv_t, sn[ok] @ Tinv_R.T
            q_ok = q[ok]
            w_d = np.ones(len(q_ok))
            n_probe = len(q_ok)
            if attached_pts is not None:
                (a_p, a_n), a_q, aw = self._attached_correspondences(attached_pts, T, depth, radius)
                sp_m, sn_m = np.vstack([sp_m, a_p]), np.vstack([sn_m, a_n])
                q_ok = np.vstack([q_ok, a_q])
                w_d = np.concatenate([w_d, aw * (cfg.depth_sigma_m / cfg.attached_sigma_m) ** 2])
                n_d = len(q_ok)
            if use_region:
                cp_m = cp[rok] @ Tinv_R.T + Tinv_t
                c0r, e0r, mur = c0[rok], e0[rok], mu[rok]
                wr = cfg.region_weight / np.maximum(var[rok], cfg.region_sigma_min_px**2)
            for _ in range(cfg.n_iterations):
                R, t = T[:3, :3], T[:3, 3]
                H = np.zeros((6, 6))
                g = np.zeros(6)
                H_att = np.zeros((6, 6))
                ga = np.zeros(6)
                if n_d:
                    p = sp_m @ R.T + t
                    n = sn_m @ R.T
                    Hd, gd = depth_system(p[:n_probe], n[:n_probe], q_ok[:n_probe], cfg.depth_sigma_m)
                    H += Hd
                    g += gd
                    if n_d > n_probe:
                        a = slice(n_probe, None)
                        H_att, ga = depth_system(p[a], n[a], q_ok[a], cfg.depth_sigma_m, w_d[a])
                        g += ga
                if use_region and n_r:
                    pc = cp_m @ R.T + t
                    if np.all(pc[:, 2] > 1e-3):
                        x = project(self.K, pc)
                        r = np.sum(e0r * (x - c0r), axis=1) - mur
                        Jx = projection_jacobian(self.K, pc)  # (N, 2, 6)
                        J = np.einsum("ni,nij->nj", e0r, Jx)
                        w = region_weights(r, wr, cfg.region_weight, cfg.region_robust_c)
                        H += (J * w[:, None]).T @ J
                        g += (J * w[:, None]).T @ r
                if n_d == 0 and n_r == 0:
                    break
                H_probe = H.copy()  # the probe's own evidence, without what it learned of the hand
                H += H_att
                if centred:
                    # the camera-frame system in the twist about the model centre (model axes)
                    A = centred_adjoint(T, c_m)
                    H_data = A.T @ H @ A
                    H_probe_c = A.T @ H_probe @ A
                    e = centred_deviation(T, T_pred, c_m)
                    d = -np.linalg.solve(H_data + lam + prior, A.T @ g + prior @ e)
                    # where the probe's own evidence alone would put the pose, from the pose after
                    # this step
                    probe_offset = -np.linalg.solve(H_probe_c + lam, A.T @ (g - ga)) - d
                    T = se3_exp(A @ d) @ T
                else:
                    T = se3_exp(-np.linalg.solve(H + lam, g)) @ T
        return T, H_data, H_probe_c, probe_offset, n_d, n_r

    def track(self, color: np.ndarray, depth: np.ndarray, dt: float = 1.0 / 30.0) -> TrackResult:
        """Track one frame from the current pose.

        Parameters
        ----------
        color : ndarray
            (H, W, 3) uint8 RGB.
        depth : ndarray
            (H, W) float32 metres, 0 = no data.
        dt : float
            Time since the last tracked frame, seconds (for the motion filter).

        Returns
        -------
        TrackResult
            The new pose; ``valid`` false (and the tracker stopped) when the track is lost.
        """
        if self.T is None:
            return TrackResult(np.eye(4), False, 0.0, 0.0, 0, 0)
        cfg = self.cfg
        depth = np.asarray(depth)
        use_region = cfg.use_region and self.hist.initialized
        centred = cfg.centred_step or cfg.motion_filter
        if centred:
            lam = np.diag([cfg.centred_tikhonov_trans] * 3 + [cfg.centred_tikhonov_rot] * 3)
        else:
            lam = np.diag([cfg.tikhonov_trans] * 3 + [cfg.tikhonov_rot] * 3)
        c_m = self.vm.center
        if cfg.motion_filter:
            T_pred, prior, P_pred = self._predict(dt)
        else:
            T_pred, prior, P_pred = self.T.copy(), np.zeros((6, 6)), np.zeros((12, 12))
        T = T_pred.copy()
        attached_pts = self.attached.points() if self.attached is not None else None
        args = (T_pred, prior, color, depth, use_region, lam, centred, attached_pts)
        T, H_data, H_probe_c, probe_offset, n_d, n_r = self._passes(T, *args)
        gate = cfg.manoeuvre_gate_m
        if cfg.motion_filter and gate > 0 and np.linalg.norm(centred_deviation(T, T_pred, c_m)[:3]) > gate:
            # A manoeuvre (the turn of a quick jerk, where the hand accelerates at 10-20 m/s^2): the data
            # pulled the pose far from the prediction. Track the frame again from there with the filter
            # loosened; the velocity then follows with that gain.
            _, prior, P_pred = self._predict(dt, cfg.manoeuvre_accel_sigma_trans)
            self.manoeuvres += 1
            args = (T_pred, prior, color, depth, use_region, lam, centred, attached_pts)
            T, H_data, H_probe_c, probe_offset, n_d, n_r = self._passes(T, *args)
        # quality of the final pose
        sp, sn, _, _ = self._view_points(T)
        _, ok, occ, seen = depth_correspondences(sp, sn, depth, self.K, cfg.valid_radius_m, cfg.occlusion_m)
        n_pts = len(sp)
        n_ok = int(np.sum(ok))
        # support among the points that can be checked: a measurement under them and no occluder in front
        # (a hand covering 75 % of the probe leaves the other 25 % to judge the pose by)
        frac = n_ok / max(int(np.sum(seen & ~occ)), 1)
        occ_frac = float(np.sum(occ)) / max(n_pts, 1)
        valid = (
            frac >= cfg.min_valid_fraction
            and n_ok >= cfg.min_valid_points
            and n_ok >= cfg.min_support_fraction * n_pts
        )
        sigma_rot = float("nan")
        # how well this frame's probe evidence alone fixes the rotation: the attached surface learns only
        # from poses the probe itself pins down (learning from a pose that the hand's own points hold
        # would carry an error in the hand model on into the hand model)
        probe_sigma_rot = float("nan")
        if centred:
            cov_probe = np.linalg.inv(H_probe_c + lam)
            probe_sigma_rot = float(np.sqrt(max(np.linalg.eigvalsh(cov_probe[3:, 3:])[-1], 0.0)))
        if valid:
            if cfg.motion_filter:
                self._correct(T, T_pred, P_pred, H_data, dt)
                sigma_rot = self.rotation_sigma()
            self.T = T
            self.since_reset_s += dt
            settled = self.since_reset_s >= cfg.attached_settle_s
            if self.attached is not None and centred and cfg.attached_conflict_sigmas > 0:
                self._check_conflict(probe_offset, H_probe_c + lam)
            if self.attached is not None and settled and frac >= cfg.attached_learn_fraction:
                if not probe_sigma_rot > cfg.attached_learn_sigma_rot:  # nan (no centred step) learns too
                    self.attached.update(T, depth, self.K, dt)
            if cfg.use_region:
                self._update_histograms(color, cfg.hist_learning_rate)
        else:
            self.T = None
        return TrackResult(T, valid, frac, occ_frac, n_d, n_r, sigma_rot, probe_sigma_rot)

    def _check_conflict(self, offset: np.ndarray, info: np.ndarray) -> None:
        """Forget the attached surface when the probe's own evidence keeps disagreeing with it.

        ``offset`` (6,) is the step (twist about the model centre) from this frame's pose to where the
        probe's own depth and region terms alone would put it, ``info`` (6, 6) their information. Whitened
        by that information, a right hand model leaves offsets of about one standard deviation that change
        sign from frame to frame; a hand model learnt at a wrong pose (a re-initialisation a few degrees
        off) holds the pose away from where the probe points, frame after frame. When the mean whitened
        offset over ``attached_conflict_frames`` frames exceeds ``attached_conflict_sigmas``, the surface
        is cleared: the probe's evidence carries the pose, and the surface is learnt again from the
        frames that pass the learning gate."""
        cfg = self.cfg
        try:
            L = np.linalg.cholesky(info)
        except np.linalg.LinAlgError:
            return
        self.conflict.append(L.T @ offset)
        n = max(int(cfg.attached_conflict_frames), 1)
        self.conflict = self.conflict[-n:]
        if len(self.conflict) < n:
            return
        if float(np.linalg.norm(np.mean(self.conflict, axis=0))) > cfg.attached_conflict_sigmas:
            assert self.attached is not None
            self.attached.clear()
            self.conflict = []
            self.attached_conflicts += 1

    def rotation_sigma(self) -> float:
        """Posterior standard deviation of the pose's rotation along its least certain axis, radians
        (the motion filter's covariance after the last frame; the probe's long axis when only a round part
        of it is visible)."""
        return float(np.sqrt(max(np.linalg.eigvalsh(self.P[3:6, 3:6])[-1], 0.0)))
