"""N-wire phantom geometry and middle-wire points (Carbajal et al. 2013, as in PLUS fCal).

An N-wire is three coplanar wires: two parallel outer wires (1 and 3) and a diagonal (2) between them. The
image plane cuts them in three dots ``p1, p2, p3``. With ``A`` the intersection of the (infinite) lines of
wires 1 and 2 and ``B`` that of wires 3 and 2, the ratio ``alpha = |p2 - p1| / |p3 - p1|`` (invariant
under the image's affine scaling along the line) places the diagonal's dot in the phantom at
``A + alpha (B - A)``.
All lengths here are millimetres in the Phantom frame; image points are pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mlrecon.errors import UserError
from mlrecon.io.plus_config import PhantomDefinition


def closest_points_between_lines(
    p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Closest points of the infinite lines ``p0 p1`` and ``q0 q1`` and their distance.

    Parameters
    ----------
    p0, p1, q0, q1 : np.ndarray
        ``(3,)`` points, mm.

    Returns
    -------
    on_p, on_q : np.ndarray
        ``(3,)`` closest points on each line.
    distance : float
        mm; ``inf`` for parallel lines.
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a, b, c = d1 @ d1, d1 @ d2, d2 @ d2
    d, e = d1 @ r, d2 @ r
    den = a * c - b * b
    if den <= 1e-12 * max(a * c, 1e-30):
        return p0, q0, float("inf")
    s = (b * e - c * d) / den
    t = (a * e - b * d) / den
    on_p = p0 + s * d1
    on_q = q0 + t * d2
    return on_p, on_q, float(np.linalg.norm(on_p - on_q))


@dataclass(frozen=True)
class NWireGeometry:
    """Derived geometry of a phantom's N-wires.

    Attributes
    ----------
    endpoints : np.ndarray
        ``(n, 3, 2, 3)`` mm: N-wire, wire, (front, back), xyz in the Phantom frame.
    intersect_12, intersect_32 : np.ndarray
        ``(n, 3)`` mm: where the diagonal's line meets the lines of wires 1 and 3.
    wire_names : list of str
        ``3 n`` names in order.
    plane_distance_range_mm : tuple of float
        Smallest and largest distance between two N-wire planes.
    plane_angle_range_rad : tuple of float
        Smallest and largest angle between two N-wire planes (0 for parallel planes).
    middle_offset_mm, end_offset_mm : np.ndarray
        ``(n,)`` expected in-plane distance from wire 1's dot to the diagonal's and to wire 3's dot, as PLUS's
        line finder estimates them (mid-diagonal projected on the 1->3 direction; outer-wire separation).
    """

    endpoints: np.ndarray
    intersect_12: np.ndarray
    intersect_32: np.ndarray
    wire_names: list[str]
    plane_distance_range_mm: tuple[float, float]
    plane_angle_range_rad: tuple[float, float]
    middle_offset_mm: np.ndarray
    end_offset_mm: np.ndarray

    @property
    def n_patterns(self) -> int:
        return int(self.endpoints.shape[0])

    @classmethod
    def from_phantom(cls, phantom: PhantomDefinition, name: str = "PhantomDefinition") -> NWireGeometry:
        """Check the N-wires (outer wires parallel, diagonal meeting both) and derive the geometry.

        Raises
        ------
        UserError
            If a pattern is not a valid N (outer wires not parallel, or the diagonal misses one of them).
        """
        ends = phantom.wire_endpoints()
        n = ends.shape[0]
        i12 = np.zeros((n, 3))
        i32 = np.zeros((n, 3))
        normals = np.zeros((n, 3))
        origins = np.zeros((n, 3))
        mid = np.zeros(n)
        end = np.zeros(n)
        for k in range(n):
            (f1, b1), (f2, b2), (f3, b3) = ends[k]
            d1, d3 = b1 - f1, b3 - f3
            scale = float(np.linalg.norm(d1) * np.linalg.norm(d3))
            if float(np.linalg.norm(np.cross(d1, d3))) > 1e-3 * max(scale, 1e-9):
                raise UserError(f"{name}: N-wire {k}: the first and third wires are not parallel")
            a, _, dist_a = closest_points_between_lines(f1, b1, f2, b2)
            b, _, dist_b = closest_points_between_lines(f3, b3, f2, b2)
            if not (dist_a < 1e-4 and dist_b < 1e-4):
                raise UserError(
                    f"{name}: N-wire {k}: the diagonal (second) wire does not meet both outer wires"
                )
            i12[k], i32[k] = a, b
            nrm = np.cross(b1 - f1, f3 - f1)
            normals[k] = nrm / np.linalg.norm(nrm)
            origins[k] = f1
            to_end = f3 - f1
            to_end = to_end / np.linalg.norm(to_end)
            mid[k] = abs(((f2 + b2) / 2 - f1) @ to_end)
            end[k] = float(np.hypot(*(b1[:2] - b3[:2])))
        dists, angles = [], []
        for i in range(n):
            for j in range(i):
                dists.append(abs((origins[j] - origins[i]) @ normals[i]))
                ang = float(np.arccos(np.clip(abs(normals[i] @ normals[j]), 0.0, 1.0)))
                angles.append(ang)
        drange = (min(dists), max(dists)) if dists else (0.0, 0.0)
        arange = (min(angles), max(angles)) if angles else (0.0, 0.0)
        names = [w.name for p in phantom.patterns for w in p.wires]
        return cls(ends, i12, i32, names, drange, arange, mid, end)

    def middle_points_phantom(self, dots_px: np.ndarray) -> np.ndarray:
        """Middle-wire (diagonal) intersection points in the Phantom frame.

        Parameters
        ----------
        dots_px : np.ndarray
            ``(..., n, 3, 2)`` segmented dots per N-wire in wire order, pixels.

        Returns
        -------
        np.ndarray
            ``(..., n, 3)`` mm.
        """
        d = np.asarray(dots_px, float)
        num = np.linalg.norm(d[..., 1, :] - d[..., 0, :], axis=-1)
        den = np.linalg.norm(d[..., 2, :] - d[..., 0, :], axis=-1)
        alpha = num / np.where(den > 0, den, np.nan)
        return self.intersect_12 + alpha[..., None] * (self.intersect_32 - self.intersect_12)

    def wire_lines(self) -> tuple[np.ndarray, np.ndarray]:
        """``(3 n, 3)`` points and unit directions of every wire line, in wire order (mm, Phantom frame)."""
        e = self.endpoints.reshape(-1, 2, 3)
        d = e[:, 1] - e[:, 0]
        return e[:, 0].copy(), d / np.linalg.norm(d, axis=1, keepdims=True)
