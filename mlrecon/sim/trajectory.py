"""Freehand probe trajectories on a phantom surface, with tremor, tilt and motion faults.

Poses are T_Ph_P: the probe frame {P} (face centre at the origin, +z into the tissue) in the phantom frame
{Ph} (x along the length, y across, z up). The face centre stays on the surface ``z = h(x, y)``; the probe z
axis is the inward surface normal tilted by a slowly varying fan/rock angle; the array (x of {P}) is held
across the direction of travel, so the image plane sweeps through the phantom.

A :class:`Trajectory` is a continuous function of time (evaluate it at camera frames, at ultrasound
acquisition times, anywhere); :func:`make_trajectory` samples it at a fixed rate.

Nominal speeds (clinical freehand scanning, 10-30 mm/s) and the distances they give at the nominal durations:

===============  ==========  ==========  =====================================================
mode             speed mm/s  nominal s   path
===============  ==========  ==========  =====================================================
linear           20          12.5        one sweep along x (~250 mm, capped by the footprint)
back-and-forth   25          22.4        sweeps to and fro along x over ~140 mm (~560 mm)
spiral           20          24          Archimedean spiral outwards from the centre (~480 mm)
free             15-25       any         random mix of the three and smooth random wander
===============  ==========  ==========  =====================================================
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from mlrecon.errors import UserError
from mlrecon.geometry.transforms import make_T, so3_exp
from mlrecon.sim.surface import FlatSurface, Surface

MODES: tuple[str, ...] = ("linear", "back-and-forth", "spiral", "free")
FAULTS: tuple[str, ...] = ("occlusion", "out-of-view", "rapid")
SPEED = {"linear": 0.020, "back-and-forth": 0.025, "spiral": 0.020, "free": 0.020}
DENSE_HZ = 500.0
# Fastest turn of the probe about its long axis that following the path asks of the hand, deg/s. Tracing a
# spiral's tight centre turns the tangent by several hundred deg/s; a sonographer lags behind it instead.
MAX_TWIST_DPS = 60.0


@dataclasses.dataclass(frozen=True)
class FaultEvent:
    """One fault interval.

    Attributes
    ----------
    kind : str
        ``"occlusion"`` (an object covers the probe), ``"out-of-view"`` (the probe leaves the camera's view)
        or ``"rapid"`` (a burst of motion faster than 0.5 m/s).
    t0, t1 : float
        Start and end, seconds from the start of the recording.
    """

    kind: str
    t0: float
    t1: float

    def active(self, t: np.ndarray | float) -> np.ndarray:
        """Boolean (same shape as t): inside [t0, t1)."""
        t = np.asarray(t, float)
        return (t >= self.t0) & (t < self.t1)


def make_fault_schedule(
    faults: Sequence[str], seconds: float, rng: np.random.Generator, *, start: float = 1.5
) -> list[FaultEvent]:
    """Place one event of each requested fault kind, non-overlapping, after ``start`` seconds.

    Durations: occlusion 0.5-2 s, out-of-view 2.5-3.5 s (leave, stay out, come back), rapid 0.4-0.6 s. They
    are separated by at least 1 s of normal scanning and end at least 0.5 s before the end.

    Raises
    ------
    UserError
        An unknown fault name, or a recording too short to hold the events.
    """
    kinds = [f for f in faults if f]
    for k in kinds:
        if k not in FAULTS:
            raise UserError(f"fault {k!r} is not one of {', '.join(FAULTS)}")
    if not kinds:
        return []
    dur = {"occlusion": (0.5, 2.0), "out-of-view": (2.5, 3.5), "rapid": (0.4, 0.6)}
    order = list(rng.permutation(len(kinds)))
    lengths = [float(rng.uniform(*dur[kinds[i]])) for i in order]
    gap = 1.0
    need = start + sum(lengths) + gap * (len(lengths) - 1) + 0.5
    if need > seconds:
        # Shrink to the shortest allowed durations before giving up.
        lengths = [dur[kinds[i]][0] for i in order]
        need = start + sum(lengths) + gap * (len(lengths) - 1) + 0.5
        if need > seconds:
            raise UserError(
                f"--seconds {seconds:g} is too short for faults {','.join(kinds)}: they need {need:.1f} s"
            )
    slack = seconds - need
    cuts = np.sort(rng.uniform(0, slack, len(lengths) + 1))
    spare = np.diff(np.concatenate([[0.0], cuts]))
    events = []
    t = start
    for i, L, s in zip(order, lengths, spare[: len(lengths)], strict=True):
        t += float(s)
        events.append(FaultEvent(kinds[i], t, t + L))
        t += L + gap
    return sorted(events, key=lambda e: e.t0)


def _smooth_noise(
    t: np.ndarray, rng: np.random.Generator, amp: float, f_lo: float, f_hi: float, n: int = 4
) -> np.ndarray:
    """Sum of ``n`` random sinusoids with frequencies in [f_lo, f_hi] Hz and total RMS about ``amp``."""
    f = rng.uniform(f_lo, f_hi, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    a = rng.normal(0, 1, n)
    a *= amp * np.sqrt(2.0) / max(float(np.linalg.norm(a)), 1e-12)
    return np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)


def _ease(s: np.ndarray) -> np.ndarray:
    """Smooth progress 0 -> 1 with zero velocity at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def _arclength_resample(path: np.ndarray, s_target: np.ndarray) -> np.ndarray:
    """Points (N, 2) at arc lengths ``s_target`` (metres) along a dense polyline ``path`` (M, 2)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return np.stack([np.interp(s_target, s, path[:, k]) for k in range(2)], axis=1)


class Trajectory:
    """A freehand scan: a continuous probe pose T_Ph_P(t) on a phantom surface.

    Parameters
    ----------
    mode : {"linear", "back-and-forth", "spiral", "free"}
    seconds : float
        Duration, seconds.
    rng : numpy.random.Generator
        Source of every random choice (start, speed variation, tilt, tremor, faults' motion).
    surface : FlatSurface or DomeSurface
        The scanned surface, in {Ph}.
    faults : sequence of FaultEvent
        ``rapid`` and ``out-of-view`` events change the motion; ``occlusion`` does not (the scene adds the
        occluder).
    tremor_m : float
        RMS of the 8-12 Hz physiological tremor per axis, metres.
    out_of_view_offset : (3,) array, optional
        Displacement (in {Ph}, metres) at the height of an out-of-view excursion; default 0.4 m sideways
        and 0.25 m up. The simulator picks one that leaves its camera's view.
    """

    def __init__(
        self,
        mode: str,
        seconds: float,
        rng: np.random.Generator,
        surface: Surface | None = None,
        faults: Sequence[FaultEvent] = (),
        tremor_m: float = 0.0001,
        out_of_view_offset: np.ndarray | None = None,
    ) -> None:
        self.out_of_view_offset = out_of_view_offset
        if mode not in MODES:
            raise UserError(f"mode {mode!r} is not one of {', '.join(MODES)}")
        if not seconds > 0:
            raise UserError(f"--seconds must be positive, got {seconds}")
        self.mode = mode
        self.seconds = float(seconds)
        self.surface: Surface = surface if surface is not None else FlatSurface()
        self.faults = list(faults)
        hx, hy = self.surface.half_extent
        # Keep the probe where the surface can be scanned (away from the edges of a dome).
        if isinstance(self.surface, FlatSurface):
            self._ax, self._ay = hx - 0.025, hy - 0.025
        else:
            self._ax, self._ay = 0.7 * self.surface.a, 0.6 * self.surface.b
        n = max(int(np.ceil(self.seconds * DENSE_HZ)) + 1, 2)
        self._td = np.linspace(0.0, self.seconds, n)
        xy, heading = self._path(mode, rng)
        self._xy = xy
        self._heading = heading
        td = self._td
        # Fan (about the array axis) and rock (about the elevation axis) tilt, plus yaw wander: slow.
        self._fan = np.deg2rad(rng.uniform(-6, 6)) + _smooth_noise(td, rng, np.deg2rad(4.0), 0.03, 0.25)
        self._rock = _smooth_noise(td, rng, np.deg2rad(2.0), 0.03, 0.3)
        self._yaw = _smooth_noise(td, rng, np.deg2rad(4.0), 0.02, 0.2)
        # Press-in (tissue compression) of the face below the nominal surface: 1-2.5 mm, slow.
        self._press = 0.0015 + _smooth_noise(td, rng, 0.0004, 0.05, 0.4)
        self._tremor = np.stack([_smooth_noise(td, rng, tremor_m, 8.0, 12.0, 3) for _ in range(3)], axis=1)
        self._excursion = np.zeros((n, 3))
        for ev in self.faults:
            self._add_fault_motion(ev, rng)

    # ----------------------------------------------------------------------------------------------
    def _path(self, mode: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Dense (N, 2) surface path and (N,) heading (radians, direction of travel) at ``self._td``."""
        td = self._td
        S = self.seconds
        ax, ay = self._ax, self._ay
        v = SPEED[mode] * rng.uniform(0.85, 1.15)
        # Speed variation of a human hand: +-20 % slowly.
        wobble = 1.0 + _smooth_noise(td, rng, 0.12, 0.05, 0.4)
        s_len = np.concatenate([[0.0], np.cumsum(0.5 * (wobble[1:] + wobble[:-1]) * np.diff(td))]) * v
        if mode == "linear":
            L = min(v * S, 2 * ax)
            progress = s_len / s_len[-1]
            s = L * (0.5 * _ease(progress) + 0.5 * progress)  # soft start and stop
            y0 = rng.uniform(-0.3, 0.3) * ay
            direction = 1.0 if rng.uniform() < 0.5 else -1.0
            x = direction * (-0.5 * L + s)
            y = y0 + 0.003 * np.sin(2 * np.pi * td / max(S, 1e-6)) + _smooth_noise(td, rng, 0.002, 0.05, 0.2)
            xy = np.stack([x, y], axis=1)
        elif mode == "back-and-forth":
            L = min(0.14, 2 * ax)
            phase = s_len / L  # one-way passes travelled
            x = -0.5 * L * np.cos(np.pi * phase)
            y = rng.uniform(-0.2, 0.2) * ay + _smooth_noise(td, rng, 0.002, 0.05, 0.2)
            xy = np.stack([x, y], axis=1)
        elif mode == "spiral":
            # Archimedean spiral r = c * theta, sized so that the path length fits v * S.
            rmax = min(ax, ay) * 0.95
            length = v * S
            # Length of r = c theta up to radius R is about R^2 / (2c): choose c, clamp the pitch to >= 8 mm.
            c = max(rmax**2 / (2 * max(length, 1e-6)), 0.008 / (2 * np.pi))
            theta_max = np.sqrt(2 * length / c)
            th = np.linspace(0, theta_max, 20000)
            dense = np.stack([c * th * np.cos(th), c * th * np.sin(th)], axis=1)
            xy = _arclength_resample(
                dense, s_len / s_len[-1] * min(length, np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1)))
            )
            r = np.linalg.norm(xy, axis=1)
            over = r > rmax
            xy[over] *= (rmax / r[over])[:, None]
        else:  # free: smooth random waypoints, mixed with short sweeps
            n_way = max(3, int(v * S / 0.04) + 2)
            way = np.stack([rng.uniform(-ax, ax, n_way), rng.uniform(-ay, ay, n_way)], axis=1)
            way[0] = rng.uniform(-0.3, 0.3, 2) * np.array([ax, ay])
            # Catmull-Rom-like smoothing by dense linear interpolation then a moving average.
            k = np.linspace(0, 1, 200 * n_way)
            dense = np.stack([np.interp(k, np.linspace(0, 1, n_way), way[:, j]) for j in range(2)], axis=1)
            w = 120
            ker = np.ones(w) / w
            dense = np.stack(
                [np.convolve(np.pad(dense[:, j], w, mode="edge"), ker, "same")[w:-w] for j in range(2)],
                axis=1,
            )
            total = float(np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1)))
            xy = _arclength_resample(dense, np.minimum(s_len, total))
        d = np.gradient(xy, axis=0)
        speed = np.linalg.norm(d, axis=1)
        heading = np.arctan2(d[:, 1], d[:, 0])
        # Where the probe is (nearly) still, keep the last heading; unwrap and smooth to avoid flips.
        still = speed < 1e-9
        if still.all():
            heading = np.zeros_like(heading)
        elif still.any():
            idx = np.where(~still, np.arange(len(heading)), 0)
            np.maximum.accumulate(idx, out=idx)
            first = int(np.argmax(~still))
            idx[:first] = first
            heading = heading[idx]
        heading = np.unwrap(heading)
        if mode in ("linear", "back-and-forth"):
            # The probe keeps its orientation when the sweep reverses (the hand does not turn round).
            heading = np.full_like(heading, 0.0 if mode == "back-and-forth" else float(np.median(heading)))
        else:
            win = int(0.8 * DENSE_HZ)
            if len(heading) > 2 * win:
                ker = np.ones(win) / win
                heading = np.convolve(np.pad(heading, win, mode="edge"), ker, "same")[win:-win]
            heading = _rate_limited(heading, np.deg2rad(MAX_TWIST_DPS) / DENSE_HZ)
        return xy, heading

    def _add_fault_motion(self, ev: FaultEvent, rng: np.random.Generator) -> None:
        td = self._td
        sel = ev.active(td)
        if not sel.any():
            return
        s = (td[sel] - ev.t0) / (ev.t1 - ev.t0)
        if ev.kind == "rapid":
            # A lift-and-shift excursion whose peak speed exceeds 0.5 m/s: d(s) = A (1 - cos 2 pi s) / 2,
            # peak speed A pi / T.
            T = ev.t1 - ev.t0
            A = rng.uniform(0.65, 0.9) * T / np.pi  # peak speed 0.65-0.9 m/s
            ang = rng.uniform(0, 2 * np.pi)
            direction = np.array([np.cos(ang), np.sin(ang), 0.35])
            direction /= np.linalg.norm(direction)
            self._excursion[sel] += (A * 0.5 * (1 - np.cos(2 * np.pi * s)))[:, None] * direction
        elif ev.kind == "out-of-view":
            # Lift and move sideways (beyond the camera's footprint), stay, come back.
            ramp = np.clip(np.minimum(s, 1 - s) / 0.35, 0, 1)
            prof = 0.5 - 0.5 * np.cos(np.pi * ramp)
            side = 1.0 if rng.uniform() < 0.5 else -1.0
            direction = (
                np.array([0.0, 0.4 * side, 0.25])
                if self.out_of_view_offset is None
                else np.asarray(self.out_of_view_offset, float)
            )
            self._excursion[sel] += prof[:, None] * direction

    # ----------------------------------------------------------------------------------------------
    def poses(self, t: np.ndarray) -> np.ndarray:
        """T_Ph_P (N, 4, 4) at times t (N,) seconds (clamped to [0, seconds])."""
        t = np.clip(np.asarray(t, float).ravel(), 0.0, self.seconds)
        td = self._td

        def at(a: np.ndarray) -> np.ndarray:
            if a.ndim == 1:
                return np.interp(t, td, a)
            return np.stack([np.interp(t, td, a[:, k]) for k in range(a.shape[1])], axis=1)

        xy = at(self._xy)
        heading = at(self._heading) + at(self._yaw)
        fan, rock, press = at(self._fan), at(self._rock), at(self._press)
        x, y = xy[:, 0], xy[:, 1]
        h = self.surface.height_at(x, y)
        n = self.surface.normal_at(x, y)
        # Frame on the surface: z_P = -n; x_P = across the travel direction, projected on the tangent plane.
        across = np.stack([-np.sin(heading), np.cos(heading), np.zeros_like(heading)], axis=1)
        z = -n
        xa = across - np.sum(across * z, axis=1, keepdims=True) * z
        xa /= np.linalg.norm(xa, axis=1, keepdims=True)
        ya = np.cross(z, xa)
        R_surf = np.stack([xa, ya, z], axis=2)  # columns
        # Fan = rotation about the array axis x_P; rock = rotation about the elevation axis y_P.
        R_tilt = so3_exp(np.stack([fan, rock, np.zeros_like(fan)], axis=1))
        R = R_surf @ R_tilt
        p = np.stack([x, y, h], axis=1) - press[:, None] * n + at(self._tremor) + at(self._excursion)
        return make_T(R, p)

    def sample(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
        """Times (N,) s at ``rate_hz`` from 0 to ``seconds`` (exclusive) and the poses (N, 4, 4) there."""
        n = max(int(np.floor(self.seconds * rate_hz + 1e-9)), 1)
        t = np.arange(n) / float(rate_hz)
        return t, self.poses(t)


def _rate_limited(a: np.ndarray, step: float) -> np.ndarray:
    """Follow ``a`` (N,) with at most ``step`` change per sample (a hand that cannot turn faster)."""
    out = np.empty_like(a)
    cur = float(a[0])
    for i, target in enumerate(a.tolist()):
        cur += min(max(target - cur, -step), step)
        out[i] = cur
    return out


def make_trajectory(
    mode: str,
    seconds: float,
    rate_hz: float,
    rng: np.random.Generator,
    surface: Surface | None = None,
    faults: Sequence[FaultEvent] = (),
    tremor_m: float = 0.0001,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample a freehand scan.

    Parameters
    ----------
    mode : {"linear", "back-and-forth", "spiral", "free"}
    seconds : float
        Duration, seconds.
    rate_hz : float
        Sampling rate, Hz.
    rng : numpy.random.Generator
    surface : FlatSurface or DomeSurface, optional
        Phantom surface in {Ph}; default a flat 280 x 140 mm top 60 mm high.
    faults : sequence of FaultEvent
        Motion faults to apply (see :func:`make_fault_schedule`).
    tremor_m : float
        RMS tremor per axis, metres.

    Returns
    -------
    t : ndarray
        (N,) seconds.
    T_Ph_P : ndarray
        (N, 4, 4) probe poses in the phantom frame.
    """
    return Trajectory(mode, seconds, rng, surface, faults, tremor_m).sample(rate_hz)


def path_length(T: np.ndarray) -> float:
    """Total distance travelled by the origin of poses (N, 4, 4), metres."""
    p = np.asarray(T)[:, :3, 3]
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
