"""Error model of a markerless RGB-D probe tracker, used to make noisy training and benchmark inputs.

A render-and-compare tracker run frame to frame (FoundationPose in the paper, ``track.icg`` here) has four
kinds of error:

- **jitter**: per-frame, nearly independent errors from depth noise, coloured slightly by the tracker's
  frame-to-frame initialisation: an AR(1) process per axis;
- **bias**: slow drift from residuals carried forward, an Ornstein-Uhlenbeck process per axis with a
  correlation time of seconds, plus an optional constant offset (a systematic error that no filter of the
  pose stream can see);
- **spikes**: short bursts (a few frames) of large error when the probe is briefly occluded or moves fast,
  with smooth onset and release;
- **missing spans**: frames without a pose (lost track, re-initialisation after a divergence).

Translation errors are in the camera frame (metres, axes x, y, z with z the viewing axis), rotation errors
are right-multiplied rotation vectors in the probe frame (radians; z is the probe's long axis), so a noisy
pose is ``R_noisy = R exp(dw)``, ``p_noisy = p + dp``.

Two parameter sets: :class:`TrackerErrorModel` () holds hand-set magnitudes chosen so that the raw error
statistics land near the paper's raw FoundationPose figures in Table 2; :func:`fitted_error_model` loads the
parameters that :func:`mlrecon.refine.fit.fit_error_model` fitted to our own tracker's residuals
(``mlrecon/models/tracker_error_fit.json``, written by ``python -m mlrecon.refine.fit``), the default for
training and for ``bench refine``. Each trial scales every magnitude by a random factor in
``[1 - spread, 1 + spread]`` so that the refiner sees a range of tracker qualities.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.signal import lfilter

from mlrecon.geometry.transforms import so3_exp

Vec3 = tuple[float, float, float]
FIT_FILE = Path(__file__).resolve().parents[1] / "models" / "tracker_error_fit.json"


@dataclasses.dataclass(frozen=True)
class TrackerErrorModel:
    """Parameters of the tracker error model (SI units; see the module docstring).

    Per-axis triples are camera x, y, z for translations and probe x, y, z for rotations.

    Attributes
    ----------
    jitter_m : tuple of 3 float
        Stationary std of the translation jitter per camera axis, m.
    jitter_rot_rad : tuple of 3 float
        Stationary std of the rotation jitter per probe axis, rad.
    jitter_ar, jitter_ar_rot : tuple of float
        Range of the AR(1) frame-to-frame coefficient of the translation and rotation jitter (one draw per
        trial each).
    bias_m : tuple of 3 float
        Stationary std of the slow translation bias per camera axis, m.
    bias_rot_rad : tuple of 3 float
        Stationary std of the slow rotation bias per probe axis, rad.
    bias_tau_s : tuple of float
        Range of the bias correlation time, s.
    offset_m, offset_rot_rad : tuple of 3 float
        Constant (systematic) error added to every frame, m and rad (zero in the training model: a constant
        offset cannot be seen in the pose stream, so a refiner cannot learn to remove it).
    spike_rate_hz : float
        Mean number of spikes per second.
    spike_frames : tuple of int
        Range of spike durations, frames.
    spike_m : tuple of float
        Range of spike translation magnitudes (peak), m.
    spike_rad : tuple of float
        Range of spike rotation magnitudes (peak), rad.
    spike_axes : tuple of 3 float
        Relative scale of the spike direction per camera axis (a direction is drawn from a normal
        distribution with these scales and normalised).
    gap_rate_hz : float
        Mean number of missing spans per second.
    gap_frames : tuple of int
        Range of missing-span lengths, frames.
    spread : float
        Per-trial relative spread of all magnitudes.
    """

    jitter_m: Vec3 = (0.45e-3, 0.45e-3, 0.9e-3)
    jitter_rot_rad: Vec3 = (float(np.deg2rad(0.3)),) * 3  # type: ignore[assignment]
    jitter_ar: tuple[float, float] = (0.0, 0.6)
    jitter_ar_rot: tuple[float, float] = (0.0, 0.6)
    bias_m: Vec3 = (0.6e-3, 0.6e-3, 1.0e-3)
    bias_rot_rad: Vec3 = (float(np.deg2rad(0.25)),) * 3  # type: ignore[assignment]
    bias_tau_s: tuple[float, float] = (2.0, 8.0)
    offset_m: Vec3 = (0.0, 0.0, 0.0)
    offset_rot_rad: Vec3 = (0.0, 0.0, 0.0)
    spike_rate_hz: float = 0.12
    spike_frames: tuple[int, int] = (1, 6)
    spike_m: tuple[float, float] = (0.006, 0.035)
    spike_rad: tuple[float, float] = (float(np.deg2rad(1.0)), float(np.deg2rad(3.5)))
    spike_axes: Vec3 = (1.0, 1.0, 2.0)
    gap_rate_hz: float = 0.03
    gap_frames: tuple[int, int] = (3, 30)
    spread: float = 0.4

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the parameters (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> TrackerErrorModel:
        """Inverse of :meth:`to_dict`; unknown keys are an error (ValueError naming them)."""
        names = {f.name for f in dataclasses.fields(TrackerErrorModel)}
        extra = sorted(set(d) - names)
        if extra:
            raise ValueError(f"unknown tracker error model parameters: {', '.join(extra)}")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if isinstance(v, list):
                kw[k] = tuple(int(x) if k in ("spike_frames", "gap_frames") else float(x) for x in v)
            else:
                kw[k] = float(v)
        return TrackerErrorModel(**kw)


def fitted_error_model(path: Path = FIT_FILE) -> TrackerErrorModel:
    """The error model fitted to our tracker's residuals (``path``: the JSON written by
    ``python -m mlrecon.refine.fit``, key ``model``); the hand-set :class:`TrackerErrorModel` () where the
    file is absent."""
    if not path.is_file():
        return TrackerErrorModel()
    return TrackerErrorModel.from_dict(json.loads(path.read_text())["model"])


def _ar1(n: int, phi: float, sigma: float, rng: np.random.Generator, dims: int) -> np.ndarray:
    """AR(1) process (n, dims) with stationary std ``sigma`` and coefficient ``phi``."""
    e = rng.normal(0.0, sigma * np.sqrt(1 - phi**2), (n, dims))
    e[0] = rng.normal(0.0, sigma, dims)
    return np.asarray(lfilter([1.0], [1.0, -phi], e, axis=0))


def _ar1_axes(n: int, phi: float, sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """AR(1) process (n, 3) with stationary std ``sigma`` (3,) per axis (one scalar draw where all are
    equal, as the hand-set model always drew, so that its random stream is unchanged)."""
    if np.all(sigma == sigma[0]):
        return _ar1(n, phi, float(sigma[0]), rng, 3)
    return _ar1(n, phi, 1.0, rng, 3) * sigma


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


def sample_errors(
    n: int, dt: float, rng: np.random.Generator, model: TrackerErrorModel | None = None, gaps: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw one trial of tracker errors.

    Parameters
    ----------
    n : int
        Frames.
    dt : float
        Frame interval, s.
    rng : numpy.random.Generator
    model : TrackerErrorModel, optional
        Defaults to :class:`TrackerErrorModel` ().
    gaps : bool
        Whether to draw missing spans.

    Returns
    -------
    dp : ndarray
        (n, 3) translation errors in the camera frame, m.
    dw : ndarray
        (n, 3) rotation errors (right-multiplied rotation vectors in the probe frame), rad.
    valid : ndarray
        (n,) bool, False on missing spans (the first and last frames are always valid).
    """
    m = model or TrackerErrorModel()
    sc = lambda: rng.uniform(1 - m.spread, 1 + m.spread)  # noqa: E731
    # The order of the draws is the hand-set model's since its first training run (the shipped weights
    # are reproducible from the seed); the rotation jitter has its own AR draw only where its range differs.
    axis_scale = np.array(m.jitter_m) * sc()
    phi = rng.uniform(*m.jitter_ar)
    phi_rot = phi if tuple(m.jitter_ar_rot) == tuple(m.jitter_ar) else rng.uniform(*m.jitter_ar_rot)
    dp = _ar1(n, phi, 1.0, rng, 3) * axis_scale
    dw = _ar1_axes(n, phi_rot, np.array(m.jitter_rot_rad) * sc(), rng)
    phi_b = float(np.exp(-dt / rng.uniform(*m.bias_tau_s)))
    dp += _ar1(n, phi_b, 1.0, rng, 3) * np.array(m.bias_m) * sc()
    dw += _ar1_axes(n, phi_b, np.array(m.bias_rot_rad) * sc(), rng)
    dp += np.array(m.offset_m)
    dw += np.array(m.offset_rot_rad)
    for start, w in _spike_profile(n, rng, m.spike_rate_hz * sc() * dt, m.spike_frames):
        sl = slice(start, start + w.size)
        mag_p = rng.uniform(*m.spike_m)
        mag_w = rng.uniform(*m.spike_rad)
        dp[sl] += w[: dp[sl].shape[0], None] * mag_p * _unit(rng, np.array(m.spike_axes))
        dw[sl] += w[: dw[sl].shape[0], None] * mag_w * _unit(rng, np.ones(3))
    valid = np.ones(n, bool)
    if gaps:
        for _ in range(int(rng.poisson(m.gap_rate_hz * n * dt))):
            length = int(rng.integers(m.gap_frames[0], m.gap_frames[1] + 1))
            start = int(rng.integers(1, max(n - length - 1, 2)))
            valid[start : start + length] = False
        valid[0] = valid[-1] = True
    return dp, dw, valid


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
    n = len(t)
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0 / 30
    dp, dw, valid = sample_errors(n, dt, rng, model, gaps)
    T = np.array(T_clean, float, copy=True)
    T[:, :3, 3] += dp
    T[:, :3, :3] = T[:, :3, :3] @ so3_exp(dw)
    return T, valid
