"""Classical pose-sequence filters, the baselines of the paper's Table 2, as array functions.

Rotations are handled on SO(3), never per Euler angle: the mean and median filters use the chordal L2 mean
and chordal L1 median (Weiszfeld) of the window's rotations projected back onto SO(3); the Kalman filter is
an error-state filter with tangent-space increments; the One Euro filter low-passes the tangent-space
increment. Translations are filtered per axis. Every function takes poses (N, 4, 4) in metres and a validity
mask (N,); missing frames are skipped (prediction only for the causal filters) and keep their input values in
the output, for callers to keep them marked missing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

import numpy as np

from mlrecon.geometry.transforms import make_T, so3_exp, so3_log


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) of matrices (..., 3, 3), by SVD with the determinant fixed to +1."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = np.where(d == 0, 1.0, d)
    return (U * D[..., None, :]) @ Vt


def chordal_mean(R: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted chordal L2 mean of rotations R (..., K, 3, 3) with weights w (..., K) -> (..., 3, 3)."""
    M = np.einsum("...k,...kij->...ij", w, R)
    return project_to_so3(M)


def chordal_median(R: np.ndarray, w: np.ndarray, iterations: int = 8) -> np.ndarray:
    """Chordal L1 median of rotations (..., K, 3, 3) with 0/1 weights w (..., K), by Weiszfeld iterations
    from the chordal mean (Hartley et al. 2011) -> (..., 3, 3)."""
    M = chordal_mean(R, w)
    for _ in range(iterations):
        d = np.linalg.norm((R - M[..., None, :, :]).reshape(R.shape[:-2] + (9,)), axis=-1)
        wi = w / np.maximum(d, 1e-9)
        M = project_to_so3(np.einsum("...k,...kij->...ij", wi, R))
    return M


def _windows(n: int, window: int, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centred window indices (N, window) clamped into range and their weights (valid and inside)."""
    if window < 1 or window % 2 != 1:
        raise ValueError(f"window must be an odd positive number of frames, got {window}")
    h = window // 2
    raw = np.arange(n)[:, None] + np.arange(-h, h + 1)[None, :]
    inside = (raw >= 0) & (raw < n)
    idx = np.clip(raw, 0, n - 1)
    return idx, (inside & valid[idx]).astype(float)


def _window_filter(
    T: np.ndarray,
    valid: np.ndarray,
    window: int,
    combine: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
) -> np.ndarray:
    """Centred moving-window pose filter; missing frames stay as they are.

    Parameters
    ----------
    T : ndarray
        (N, 4, 4) poses, m.
    valid : ndarray
        (N,) bool.
    window : int
        Odd window length, frames.
    combine : callable
        ``(Tw (N, K, 4, 4), w (N, K))`` -> ``(R (N, 3, 3), p (N, 3))``: each frame's window of poses and their
        weights (0 outside the sequence and on missing frames) to the filtered rotation and translation.

    Returns
    -------
    ndarray
        (N, 4, 4).
    """
    T = np.asarray(T, float)
    valid = np.asarray(valid, bool)
    out = T.copy()
    if not valid.any():
        return out
    idx, w = _windows(len(T), window, valid)
    R, p = combine(T[idx], w)
    out[valid] = make_T(R, p)[valid]
    return out


def mean_filter(T: np.ndarray, valid: np.ndarray, window: int = 15) -> np.ndarray:
    """Centred moving mean over ``window`` frames (odd): per-axis translation mean, chordal rotation mean.

    Parameters
    ----------
    T : ndarray
        (N, 4, 4) poses, m.
    valid : ndarray
        (N,) bool.
    window : int
        Odd window length, frames; truncated at the ends and over missing frames.

    Returns
    -------
    ndarray
        (N, 4, 4).
    """

    def mean(Tw: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = w / np.maximum(w.sum(-1, keepdims=True), 1.0)
        return chordal_mean(Tw[..., :3, :3], w), np.einsum("nk,nkj->nj", w, Tw[..., :3, 3])

    return _window_filter(T, valid, window, mean)


def median_filter(T: np.ndarray, valid: np.ndarray, window: int = 15) -> np.ndarray:
    """Centred moving median over ``window`` frames (odd): per-axis translation median, chordal L1 median
    of the rotations. Shapes as :func:`mean_filter`."""

    def median(Tw: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # windows without a valid pose (those of missing frames, which are not filtered) give zeros
        has = (w > 0).any(-1)
        p = np.zeros(Tw.shape[:1] + (3,))
        p[has] = np.nanmedian(np.where(w[has, :, None] > 0, Tw[has, :, :3, 3], np.nan), axis=1)
        return chordal_median(Tw[..., :3, :3], w), p

    return _window_filter(T, valid, window, median)


class _CausalPoseFilter(Protocol):
    """A filter fed one pose (or None when missing) at a time, in time order."""

    def step(self, t: float, T: np.ndarray | None) -> np.ndarray | None: ...


def _run_causal(f: _CausalPoseFilter, t: np.ndarray, T: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Step a causal pose filter over a sequence: t (N,) s, T (N, 4, 4), valid (N,) -> (N, 4, 4).

    Frames the filter returns None for (nothing yet to report) keep their input pose.
    """
    out = np.array(T, float, copy=True)
    for i in range(len(t)):
        r = f.step(float(t[i]), T[i] if valid[i] else None)
        if r is not None:
            out[i] = r
    return out


@dataclasses.dataclass
class KalmanParams:
    """Constant-velocity Kalman filter noise levels (defaults tuned for APE / ARE on simulated free scans
    of the training distribution, not on the benchmark's held-out trials).

    Attributes
    ----------
    meas_pos_m : float
        Measurement noise std of the position, m.
    meas_rot_rad : float
        Measurement noise std of the rotation, rad.
    accel_m_s2 : float
        White-acceleration process noise density, m s^-2 / sqrt(Hz).
    ang_accel_rad_s2 : float
        White angular-acceleration process noise density, rad s^-2 / sqrt(Hz).
    """

    meas_pos_m: float = 1.5e-3
    meas_rot_rad: float = float(np.deg2rad(0.5))
    accel_m_s2: float = 0.03
    ang_accel_rad_s2: float = 0.3


class ConstantVelocityKalman:
    """Causal constant-velocity Kalman filter on SE(3) poses.

    Translation: the linear filter on (p, v). Rotation: an error-state filter on (R, omega) with the
    right-perturbation R_true = R exp(dtheta), prediction R <- R exp(omega dt), innovation
    log(R_pred^T R_meas) in the tangent space, and the correction applied as R <- R exp(dtheta).
    """

    def __init__(self, params: KalmanParams | None = None) -> None:
        self.p = params or KalmanParams()
        self.t: float | None = None

    def _q(self, dt: float, density: float) -> np.ndarray:
        q = density**2
        return q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])

    def step(self, t: float, T: np.ndarray | None) -> np.ndarray | None:
        """Advance to time ``t`` (s) with measurement ``T`` (4, 4) or None (missing: predict only).

        Returns the filtered pose (4, 4), or None before the first measurement and at missing frames.
        """
        if self.t is None:
            if T is None:
                return None
            self.t = t
            self.pos = np.asarray(T, float)[:3, 3].copy()
            self.vel = np.zeros(3)
            self.R = np.asarray(T, float)[:3, :3].copy()
            self.omega = np.zeros(3)
            self.Pp = np.diag([self.p.meas_pos_m**2, 0.1**2])  # per axis, (p, v) shared by the 3 axes
            self.Pr = np.diag([self.p.meas_rot_rad**2, 1.0**2])
            return np.asarray(T, float).copy()
        dt = max(t - self.t, 0.0)
        self.t = t
        F = np.array([[1.0, dt], [0.0, 1.0]])
        self.pos = self.pos + self.vel * dt
        self.Pp = F @ self.Pp @ F.T + self._q(dt, self.p.accel_m_s2)
        self.R = self.R @ so3_exp(self.omega * dt)
        self.Pr = F @ self.Pr @ F.T + self._q(dt, self.p.ang_accel_rad_s2)
        if T is None:
            return None
        T = np.asarray(T, float)
        # Translation update (scalar innovation per axis, same gain on the three axes).
        S = self.Pp[0, 0] + self.p.meas_pos_m**2
        K = self.Pp[:, 0] / S
        y = T[:3, 3] - self.pos
        self.pos = self.pos + K[0] * y
        self.vel = self.vel + K[1] * y
        self.Pp = self.Pp - np.outer(K, self.Pp[0, :])
        # Rotation update in the tangent space at the prediction.
        S = self.Pr[0, 0] + self.p.meas_rot_rad**2
        K = self.Pr[:, 0] / S
        z = so3_log(self.R.T @ T[:3, :3])
        self.R = self.R @ so3_exp(K[0] * z)
        self.omega = self.omega + K[1] * z
        self.Pr = self.Pr - np.outer(K, self.Pr[0, :])
        return make_T(self.R, self.pos)


def kalman_filter(
    t: np.ndarray, T: np.ndarray, valid: np.ndarray, params: KalmanParams | None = None
) -> np.ndarray:
    """Run :class:`ConstantVelocityKalman` over a sequence: t (N,) s, T (N, 4, 4), valid (N,) -> (N, 4, 4)."""
    return _run_causal(ConstantVelocityKalman(params), t, T, valid)


@dataclasses.dataclass
class OneEuroParams:
    """One Euro filter settings (Casiez et al. 2012); defaults tuned like :class:`KalmanParams`.

    Attributes
    ----------
    min_cutoff_hz : float
        Cutoff at rest, Hz (translation and rotation).
    beta_pos : float
        Cutoff increase per unit speed, Hz per (m/s).
    beta_rot : float
        Cutoff increase per unit angular speed, Hz per (rad/s).
    d_cutoff_hz : float
        Cutoff of the speed estimate, Hz.
    """

    min_cutoff_hz: float = 4.0
    beta_pos: float = 100.0
    beta_rot: float = 10.0
    d_cutoff_hz: float = 1.0


def _alpha(cutoff_hz: float, dt: float) -> float:
    tau = 1.0 / (2 * np.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt)


class OneEuro:
    """Causal One Euro filter on poses: per-axis translation, rotation by a low-passed tangent-space step
    R <- R exp(alpha log(R^T R_meas))."""

    def __init__(self, params: OneEuroParams | None = None) -> None:
        self.p = params or OneEuroParams()
        self.t: float | None = None

    def step(self, t: float, T: np.ndarray | None) -> np.ndarray | None:
        """Filter one measurement (None when missing: nothing changes, None is returned)."""
        if T is None:
            return None
        T = np.asarray(T, float)
        if self.t is None:
            self.t, self.pos, self.R = t, T[:3, 3].copy(), T[:3, :3].copy()
            self.dpos, self.dR = np.zeros(3), np.zeros(3)
            return T.copy()
        dt = t - self.t
        if dt <= 0:
            return make_T(self.R, self.pos)
        self.t = t
        p = self.p
        a_d = _alpha(p.d_cutoff_hz, dt)
        v = (T[:3, 3] - self.pos) / dt
        self.dpos = a_d * v + (1 - a_d) * self.dpos
        a = _alpha(p.min_cutoff_hz + p.beta_pos * float(np.linalg.norm(self.dpos)), dt)
        self.pos = self.pos + a * (T[:3, 3] - self.pos)
        z = so3_log(self.R.T @ T[:3, :3])
        self.dR = a_d * (z / dt) + (1 - a_d) * self.dR
        a = _alpha(p.min_cutoff_hz + p.beta_rot * float(np.linalg.norm(self.dR)), dt)
        self.R = self.R @ so3_exp(a * z)
        return make_T(self.R, self.pos)


def one_euro_filter(
    t: np.ndarray, T: np.ndarray, valid: np.ndarray, params: OneEuroParams | None = None
) -> np.ndarray:
    """Run :class:`OneEuro` over a sequence: t (N,) s, T (N, 4, 4), valid (N,) -> (N, 4, 4)."""
    return _run_causal(OneEuro(params), t, T, valid)
