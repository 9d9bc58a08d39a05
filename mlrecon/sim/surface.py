"""Scanning surfaces of the phantoms, in the phantom frame {Ph}: x along the length, y across, z up.

A surface is a height field ``z = h(x, y)`` over a rectangular footprint; the probe face rests on it.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class FlatSurface:
    """A flat rectangular top at height ``height`` (phantoms A and B, the N-wire and water-tank scenes).

    Attributes
    ----------
    size_x, size_y : float
        Footprint extents, metres, centred on the origin.
    height : float
        z of the top surface, metres.
    """

    size_x: float = 0.28
    size_y: float = 0.14
    height: float = 0.06

    @property
    def half_extent(self) -> tuple[float, float]:
        return 0.5 * self.size_x, 0.5 * self.size_y

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Surface height (same shape as x), metres."""
        return np.full(np.broadcast(np.asarray(x), np.asarray(y)).shape, self.height)

    def normal_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Unit outward normals (..., 3)."""
        shape = np.broadcast(np.asarray(x), np.asarray(y)).shape
        n = np.zeros(shape + (3,))
        n[..., 2] = 1.0
        return n


@dataclasses.dataclass(frozen=True)
class DomeSurface:
    """A breast-like dome: ``h = base + dome * (1 - r^2)`` with ``r^2 = (x/a)^2 + (y/b)^2`` (phantom C).

    Outside the ellipse r = 1 the height is ``base`` (the flat rim of the phantom).

    Attributes
    ----------
    a, b : float
        Semi-axes of the dome's footprint along x and y, metres.
    base : float
        Height of the rim, metres.
    dome : float
        Height of the dome above the rim at its apex, metres.
    rim : float
        Width of the flat rim around the dome, metres.
    """

    a: float = 0.11
    b: float = 0.08
    base: float = 0.015
    dome: float = 0.05
    rim: float = 0.01

    @property
    def half_extent(self) -> tuple[float, float]:
        return self.a + self.rim, self.b + self.rim

    @property
    def size_x(self) -> float:
        return 2 * (self.a + self.rim)

    @property
    def size_y(self) -> float:
        return 2 * (self.b + self.rim)

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, float), np.asarray(y, float)
        r2 = (x / self.a) ** 2 + (y / self.b) ** 2
        return self.base + self.dome * np.clip(1.0 - r2, 0.0, None)

    def normal_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        inside = (x / self.a) ** 2 + (y / self.b) ** 2 < 1.0
        gx = np.where(inside, -2.0 * self.dome * x / self.a**2, 0.0)
        gy = np.where(inside, -2.0 * self.dome * y / self.b**2, 0.0)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


Surface = FlatSurface | DomeSurface
