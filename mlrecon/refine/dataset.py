"""Training and benchmark data for the Pose Refiner: clean trajectories paired with tracker-like noise."""

from __future__ import annotations

import dataclasses

import numpy as np

from mlrecon.refine.encoding import encode_poses, normalise, reference
from mlrecon.refine.gaps import fill_missing
from mlrecon.refine.noise import TrackerErrorModel, corrupt
from mlrecon.refine.trajectories import MODES, make_clean_trajectory, make_sim_trajectory

MODE_WEIGHTS: tuple[float, ...] = (0.2, 0.2, 0.2, 0.4)
"""Sampling weights of :data:`mlrecon.refine.trajectories.MODES` (free combinations the most)."""
SIM_FRACTION: float = 0.5
"""Share of training scans drawn from the simulator's trajectory model; the rest from the refiner's own."""
SOURCES: tuple[str, ...] = ("sim", "own")


@dataclasses.dataclass
class Scan:
    """One simulated scan.

    Attributes
    ----------
    mode : str
    t : ndarray
        (N,) s.
    clean : ndarray
        (N, 4, 4) true poses T_C_P, m.
    noisy : ndarray
        (N, 4, 4) tracker-like poses (garbage where ``valid`` is false).
    valid : ndarray
        (N,) bool.
    """

    mode: str
    source: str
    t: np.ndarray
    clean: np.ndarray
    noisy: np.ndarray
    valid: np.ndarray


def make_scan(
    rng: np.random.Generator,
    mode: str | None = None,
    seconds: float | None = None,
    rate_hz: float = 30.0,
    model: TrackerErrorModel | None = None,
    source: str | None = None,
) -> Scan:
    """One scan: a clean trajectory and its noisy version.

    Parameters
    ----------
    rng : numpy.random.Generator
    mode : str, optional
        Trajectory mode; random by :data:`MODE_WEIGHTS` if None.
    seconds : float, optional
        Duration; uniform in 20-80 s if None.
    rate_hz : float
        Pose rate, Hz.
    model : TrackerErrorModel, optional
    source : {"sim", "own"}, optional
        Trajectory model: the simulator's (:func:`mlrecon.refine.trajectories.make_sim_trajectory`) or the
        refiner's own (:func:`mlrecon.refine.trajectories.make_clean_trajectory`); random by
        :data:`SIM_FRACTION` if None.
    """
    if source is None:
        source = "sim" if rng.random() < SIM_FRACTION else "own"
    if source not in SOURCES:
        raise ValueError(f"unknown trajectory source {source!r}; expected one of {', '.join(SOURCES)}")
    if mode is None:
        mode = str(rng.choice(MODES, p=MODE_WEIGHTS))
    if seconds is None:
        seconds = float(rng.uniform(20.0, 80.0))
    make = make_sim_trajectory if source == "sim" else make_clean_trajectory
    t, clean = make(mode, seconds, rate_hz, rng)
    noisy, valid = corrupt(t, clean, rng, model)
    return Scan(mode, source, t, clean, noisy, valid)


class WindowSampler:
    """Random training windows drawn from a set of scans.

    Each scan is encoded once: the noisy input with its gaps filled by interpolation (as at inference) and
    the clean target, both (9, N) float32. :meth:`batch` cuts windows of ``window`` frames and normalises
    input and target with the input's first-frame position.
    """

    def __init__(self, scans: list[Scan], window: int) -> None:
        self.window = window
        self.inputs: list[np.ndarray] = []
        self.targets: list[np.ndarray] = []
        for s in scans:
            if len(s.t) < window:
                continue
            self.inputs.append(encode_poses(fill_missing(s.t, s.noisy, s.valid)))
            self.targets.append(encode_poses(s.clean))
        if not self.inputs:
            raise ValueError(f"no scan is at least {window} frames long")

    def __len__(self) -> int:
        return len(self.inputs)

    def batch(self, rng: np.random.Generator, scan_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised (input, target) windows, each (B, 9, window) float32, for the given scan indices."""
        xs, ys = [], []
        for i in scan_ids:
            n = self.inputs[i].shape[1]
            a = int(rng.integers(0, n - self.window + 1))
            x = self.inputs[i][:, a : a + self.window]
            y = self.targets[i][:, a : a + self.window]
            ref = reference(x)
            xs.append(normalise(x, ref))
            ys.append(normalise(y, ref))
        return np.stack(xs).astype(np.float32), np.stack(ys).astype(np.float32)
