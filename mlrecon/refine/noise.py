"""Error model of a markerless RGB-D probe tracker, used to make noisy training and benchmark inputs.

A render-and-compare tracker run frame to frame (FoundationPose in the paper) has four kinds of error:

- **jitter**: per-frame, nearly independent errors from depth noise, coloured slightly by the tracker's
  frame-to-frame initialisation: an AR(1) process per axis, larger along the camera's viewing axis (depth);
- **bias**: slow drift from residuals carried forward, an Ornstein-Uhlenbeck process per axis with a
  correlation time of seconds;
- **spikes**: short bursts (a few frames) of large error when the probe is briefly occluded or moves fast,
  with smooth onset and release;
- **missing spans**: frames without a pose (lost track, re-initialisation after a divergence).

Translation errors are in the camera frame (metres), rotation errors are right-multiplied rotation vectors in
the probe frame (radians). The default magnitudes are chosen so that the raw error statistics on 30 Hz
freehand scans land near the paper's raw FoundationPose figures in Table 2 (APE about 1.5 mm, ARE about
0.75 deg, maximum drift about 25 mm, maximum rotation error about 2.6 deg); each trial scales every magnitude
by a random factor in ``[1 - spread, 1 + spread]`` so that the refiner sees a range of tracker qualities.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.signal import lfilter

from mlrecon.geometry.transforms import so3_exp


@dataclasses.dataclass(frozen=True)
class TrackerErrorModel:
    """Parameters of the tracker error model (SI units; see the module docstring).

    Attributes
    ----------
    jitter_xy_m, jitter_z_m : float
        Stationary std of the translation jitter across and along the camera's viewing axis, m.
    jitter_rot_rad : float
        Stationary std of the rotation jitter per axis, rad.
    jitter_ar : tuple of float
        Range of the AR(1) frame-to-frame coefficient of the jitter.
    bias_xy_m, bias_z_m : float
        Stationary std of the slow bias across and along the viewing axis, m.
    bias_rot_rad : float
        Stationary std of the rotation bias per axis, rad.
    bias_tau_s : tuple of float
        Range of the bias correlation time, s.
    spike_rate_hz : float
        Mean number of spikes per second.
    spike_frames : tuple of int
        Range of spike durations, frames.
    spike_m : tuple of float
        Range of spike translation magnitudes, m.
    spike_rad : tuple of float
        Range of spike rotation magnitudes, rad.
    gap_rate_hz : float
        Mean number of missing spans per second.
    gap_frames : tuple of int
        Range of missing-span lengths, frames.
    spread : float
        Per-trial relative spread of all magnitudes.
    """

    jitter_xy_m: float = 0.45e-3
    jitter_z_m: float = 0.9e-3
    jitter_rot_rad: float = np.deg2rad(0.3)
    jitter_ar: tuple[float, float] = (0.0, 0.6)
    bias_xy_m: float = 0.6e-3
    bias_z_m: float = 1.0e-3
    bias_rot_rad: float = np.deg2rad(0.25)
    bias_tau_s: tuple[float, float] = (2.0, 8.0)
    spike_rate_hz: float = 0.12
    spike_frames: tuple[int, int] = (1, 6)
    spike_m: tuple[float, float] = (0.006, 0.035)
    spike_rad: tuple[float, float] = (np.deg2rad(1.0), np.deg2rad(3.5))
    gap_rate_hz: float = 0.03
    gap_frames: tuple[int, int] = (3, 30)
    spread: float = 0.4


def _ar1(n: int, phi: float, sigma: float, rng: np.random.Generator, dims: int) -> np.ndarray:
    """AR(1) process (n, dims) with stationary std ``sigma`` and coefficient ``phi``."""
    e = rng.normal(0.0, sigma * np.sqrt(1 - phi**2), (n, dims))
    e[0] = rng.normal(0.0, sigma, dims)
    return np.asarray(lfilter([1.0], [1.0, -phi], e, axis=0))


def _spike_profile(n: int, rng: np.random.Generator, rate_per_frame: float, frames: tuple[int, int]) -> list:
    """Random spike windows: list of (start, weights (L,)) with a raised-cosine onset and release."""
    out = []
    k = int(rng.poisson(rate_per_frame * n))
    for _ in range(k):
        length = int(rng.integers(frames[0], frames[1] + 1))
        start = int(rng.integers(0, max(n - length, 1)))
        w = np.sin(np.pi * (np.arange(length) + 0.5) / length) ** 0.5
        out.append((start, w))
    return out


def _unit(rng: np.random.Generator, scale: np.ndarray) -> np.ndarray:
    v = rng.normal(0, 1, 3) * scale
    return v / np.linalg.norm(v)


def corrupt(
    t: np.ndarray,
    T_clean: np.ndarray,
    rng: np.random.Generator,
    model: TrackerErrorModel | None = None,
    gaps: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Make a tracker-like noisy pose sequence from a clean one.

    Parameters
    ----------
    t : ndarray
        (N,) frame times, s, uniformly spaced.
    T_clean : ndarray
        (N, 4, 4) clean poses T_C_P, metres.
    rng : numpy.random.Generator
    model : TrackerErrorModel, optional
        Defaults to :class:`TrackerErrorModel` ().
    gaps : bool
        Whether to drop missing spans.

    Returns
    -------
    T_noisy : ndarray
        (N, 4, 4) noisy poses; at missing frames they hold the noisy pose anyway (callers must use ``valid``).
    valid : ndarray
        (N,) bool, False on missing spans.
    """
    m = model or TrackerErrorModel()
    n = len(t)
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0 / 30
    sc = lambda: rng.uniform(1 - m.spread, 1 + m.spread)  # noqa: E731
    axis_scale = np.array([m.jitter_xy_m, m.jitter_xy_m, m.jitter_z_m]) * sc()
    phi = rng.uniform(*m.jitter_ar)
    dp = _ar1(n, phi, 1.0, rng, 3) * axis_scale
    dw = _ar1(n, phi, m.jitter_rot_rad * sc(), rng, 3)
    tau = rng.uniform(*m.bias_tau_s)
    phi_b = float(np.exp(-dt / tau))
    dp += _ar1(n, phi_b, 1.0, rng, 3) * np.array([m.bias_xy_m, m.bias_xy_m, m.bias_z_m]) * sc()
    dw += _ar1(n, phi_b, m.bias_rot_rad * sc(), rng, 3)
    for start, w in _spike_profile(n, rng, m.spike_rate_hz * sc() * dt, m.spike_frames):
        sl = slice(start, start + w.size)
        mag_p = rng.uniform(*m.spike_m)
        mag_w = rng.uniform(*m.spike_rad)
        dp[sl] += w[: dp[sl].shape[0], None] * mag_p * _unit(rng, np.array([1.0, 1.0, 2.0]))
        dw[sl] += w[: dw[sl].shape[0], None] * mag_w * _unit(rng, np.ones(3))
    T = np.array(T_clean, float, copy=True)
    T[:, :3, 3] += dp
    T[:, :3, :3] = T[:, :3, :3] @ so3_exp(dw)
    valid = np.ones(n, bool)
    if gaps:
        for _ in range(int(rng.poisson(m.gap_rate_hz * n * dt))):
            length = int(rng.integers(m.gap_frames[0], m.gap_frames[1] + 1))
            start = int(rng.integers(1, max(n - length - 1, 2)))
            valid[start : start + length] = False
        valid[0] = valid[-1] = True
    return T, valid
