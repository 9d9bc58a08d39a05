"""Clean freehand probe trajectories for training and benchmarking the Pose Refiner.

A small, self-contained trajectory model in the spirit of the simulator's scan modes: a probe held about
0.45 m in front of an RGB-D camera, its face towards the phantom (probe z roughly along camera z), swept
linearly, back and forth, along a spiral, or freely (a random mix of the three with hand tremor-free smooth
wander). Positions are metres in the camera frame, poses T_C_P (N, 4, 4).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from mlrecon.geometry.transforms import make_T, so3_exp

MODES: tuple[str, ...] = ("linear", "back-and-forth", "spiral", "free")


def _smooth_noise(
    t: np.ndarray, rng: np.random.Generator, amp: float, f_max: float, n: int = 4
) -> np.ndarray:
    """Sum of ``n`` random sinusoids below ``f_max`` Hz, amplitude about ``amp``; t (N,) s -> (N,)."""
    f = rng.uniform(0.02, f_max, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    a = rng.normal(0, amp / np.sqrt(n), n)
    return np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)


def _ease(s: np.ndarray) -> np.ndarray:
    """Smooth 0 -> 1 progress with zero velocity at both ends (s in [0, 1])."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(s, 0.0, 1.0))


def _path(mode: str, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Probe path (N, 3) in a scan frame (x along the sweep, y across, z towards the phantom), metres."""
    T = max(float(t[-1] - t[0]), 1e-6)
    s = (t - t[0]) / T
    p = np.zeros((t.size, 3))
    if mode == "linear":
        length = rng.uniform(0.15, 0.30)
        p[:, 0] = length * _ease(s)
    elif mode == "back-and-forth":
        length = rng.uniform(0.06, 0.14)
        cycles = rng.uniform(1.5, 3.5)
        p[:, 0] = 0.5 * length * (1 - np.cos(2 * np.pi * cycles * s))
    elif mode == "spiral":
        turns = rng.uniform(1.0, 2.5)
        r0, r1 = rng.uniform(0.01, 0.02), rng.uniform(0.04, 0.07)
        ang = 2 * np.pi * turns * _ease(s)
        r = r0 + (r1 - r0) * s
        p[:, 0] = r * np.cos(ang) - r0
        p[:, 1] = r * np.sin(ang)
    elif mode == "free":
        # Two to four of the other motions joined end to end, each at least a tenth of the scan, at a
        # realistic scale for its duration (a full sweep takes about 20 s).
        n_seg = int(rng.integers(2, 5))
        frac = rng.uniform(1.0, 3.0, n_seg)
        edges = np.concatenate([[0.0], np.cumsum(frac / frac.sum())])
        edges[-1] = 1.0
        offset = np.zeros(3)
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            sel = (s >= a) & (s <= b)
            if np.count_nonzero(sel) < 2:
                continue
            sub = str(rng.choice(["linear", "back-and-forth", "spiral"]))
            seg = _path(sub, t[sel], rng) * min(1.0, (b - a) * T / 20.0)
            yaw = rng.uniform(-np.pi, np.pi)
            c, sn = np.cos(yaw), np.sin(yaw)
            seg = seg @ np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]]).T
            p[sel] = seg - seg[0] + offset
            offset = p[sel][-1]
        # Round off the joins (a hand does not turn in one frame): Gaussian smoothing, sigma 0.3 s.
        dt = T / max(t.size - 1, 1)
        p = gaussian_filter1d(p, sigma=0.3 / dt, axis=0, mode="nearest")
    else:
        raise ValueError(f"unknown trajectory mode {mode!r}; expected one of {', '.join(MODES)}")
    # Slow freehand wander on top of the nominal path.
    for k, amp in enumerate((0.006, 0.006, 0.003)):
        p[:, k] += _smooth_noise(t, rng, amp, 0.3)
    return p


def make_clean_trajectory(
    mode: str, seconds: float, rate_hz: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One clean probe trajectory.

    Parameters
    ----------
    mode : {"linear", "back-and-forth", "spiral", "free"}
    seconds : float
        Duration, s.
    rate_hz : float
        Pose rate, Hz.
    rng : numpy.random.Generator

    Returns
    -------
    t : ndarray
        (N,) times in seconds from 0.
    T : ndarray
        (N, 4, 4) poses T_C_P, metres.
    """
    n = max(int(round(seconds * rate_hz)), 2)
    t = np.arange(n) / rate_hz
    p_scan = _path(mode, t, rng)
    # Scan frame in the camera: a random in-plane heading, a small table tilt, 0.35-0.55 m away.
    heading = rng.uniform(-np.pi, np.pi)
    R_C_S = so3_exp(np.array([rng.normal(0, 0.15), rng.normal(0, 0.15), 0.0])) @ so3_exp(
        np.array([0.0, 0.0, heading])
    )
    origin = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.35, 0.55)])
    pos = origin + p_scan @ R_C_S.T
    # Orientation: probe z along the scan frame's z, x along the sweep, with smooth tilts (rad).
    base_tilt = np.array([rng.normal(0, 0.2), rng.normal(0, 0.2), rng.uniform(-np.pi, np.pi)])
    w = np.stack([_smooth_noise(t, rng, a, 0.4) for a in (0.12, 0.12, 0.15)], axis=-1) + base_tilt
    R = R_C_S @ so3_exp(w)
    return t, make_T(R, pos)


def camera_from_phantom(rng: np.random.Generator, top_m: float = 0.06) -> np.ndarray:
    """A random camera placement T_C_Ph drawn like the simulator's freehand scene.

    As :class:`mlrecon.sim.scene.FreehandScene`: the phantom rotated up to 20 degrees on the table, the
    camera 0.55-0.75 m from a point 0.6 of the way up the phantom, 20-40 degrees from vertical, any azimuth.
    """
    from mlrecon.geometry.transforms import invert, look_at

    yaw = rng.uniform(-0.35, 0.35)
    T_W_Ph = make_T(so3_exp(np.array([0.0, 0.0, yaw])), np.array([*rng.uniform(-0.03, 0.03, 2), 0.0]))
    target = T_W_Ph[:3, 3] + np.array([0.0, 0.0, 0.6 * top_m])
    dist = rng.uniform(0.55, 0.75)
    tilt = np.deg2rad(rng.uniform(20, 40))
    az = rng.uniform(0, 2 * np.pi)
    eye = target + dist * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    T_W_C = look_at(eye, target, -np.array([np.cos(az), np.sin(az), 0.0]))
    return invert(T_W_C) @ T_W_Ph


def make_sim_trajectory(
    mode: str, seconds: float, rate_hz: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A clean scan from the simulator's trajectory model (:func:`mlrecon.sim.trajectory.make_trajectory`)
    on a flat (phantoms A, B) or dome (phantom C) surface, seen from a random camera placement.

    Returns t (N,) s and T_C_P (N, 4, 4), metres, like :func:`make_clean_trajectory`.
    """
    from mlrecon.sim.surface import DomeSurface, FlatSurface
    from mlrecon.sim.trajectory import make_trajectory

    surface = DomeSurface() if rng.random() < 1.0 / 3.0 else FlatSurface()
    top = surface.base + surface.dome if isinstance(surface, DomeSurface) else surface.height
    T_C_Ph = camera_from_phantom(rng, top)
    t, T_Ph_P = make_trajectory(mode, seconds, rate_hz, rng, surface)
    return t, T_C_Ph @ T_Ph_P
