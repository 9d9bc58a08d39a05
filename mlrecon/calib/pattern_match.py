"""Matching candidate dots to the N-wire patterns (PLUS's ``PlusFidLineFinder`` + ``PlusFidLabeling``).

1. Two-dot lines: pairs whose distance matches a pattern's outer-wire separation (tolerance 4 mm) and
   whose direction lies within ``[MinTheta, MaxTheta]`` (either way round).
2. Three-dot lines: a third dot within ``CollinearPointsMaxDistanceFromLineMm`` of a two-dot line, at the
   expected distance of the diagonal's dot from the line's start (tolerance 15 mm), on the line's side.
   Lines are ranked by total dot intensity.
3. Pattern: the first combination (in rank order) of ``n`` lines where every pair is either near-parallel
   (angle below ``AngleToleranceDegrees``) with a perpendicular distance inside the range of distances
   between the phantom's N-wire planes (``MaxLinePairDistanceErrorPercent`` margin) and a shift along the
   lines below ``MaxLineShiftMm``, or at an angle within the range of angles between N-wire planes.
4. Labels: lines ordered by the row of their middle (top first = first pattern of the PhantomDefinition),
   dots in a line ordered by decreasing column (wire 1 at the largest ``u``).
All distances derive from the PhantomDefinition and the ``Segmentation`` element: nothing is specific to one
phantom.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from mlrecon.calib.nwire import NWireGeometry
from mlrecon.calib.wire_segmentation import Dots, SegmentationParams

END_TOLERANCE_MM = 4.0
MIDDLE_TOLERANCE_MM = 15.0


@dataclass(frozen=True)
class Line:
    """Dot indices (sorted), start and end dot index, total intensity."""

    points: tuple[int, ...]
    start: int
    end: int
    intensity: float


def _accept_angle(angle: float, lo: float, hi: float) -> bool:
    """PLUS's half-space angle test: the line direction (either way) within ``(lo, hi)`` radians."""
    if lo < angle < hi:
        return True
    if hi < np.pi / 2 and lo > -np.pi / 2:
        return angle < hi - np.pi or angle > lo + np.pi
    if hi > np.pi / 2:
        return hi - np.pi > angle > lo - np.pi
    if lo < -np.pi / 2:
        return hi + np.pi > angle > lo + np.pi
    return False


def _point_line_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    n = np.linalg.norm(d)
    if n == 0:
        return float(np.linalg.norm(p - a))
    return float(abs(d[0] * (p[1] - a[1]) - d[1] * (p[0] - a[0])) / n)


def _make_line(points: tuple[int, ...], xy: np.ndarray, inten: np.ndarray) -> Line:
    """Start = dot with the largest x, end = farthest from it, start re-chosen as farthest from end."""
    pts = list(points)
    start = max(pts, key=lambda i: xy[i, 0])
    end = max(pts, key=lambda i: np.linalg.norm(xy[i] - xy[start]))
    start = max(pts, key=lambda i: np.linalg.norm(xy[i] - xy[end]))
    return Line(tuple(sorted(pts)), start, end, float(inten[pts].sum()))


def _line_angle(line: Line, xy: np.ndarray) -> float:
    d = xy[line.end] - xy[line.start]
    return float(np.arctan2(d[1], d[0]))


def _angle_between(l1: Line, l2: Line, xy: np.ndarray) -> float:
    """Angle between two lines' directions folded into ``[0, pi/2]``."""
    d1 = xy[l1.end] - xy[l1.start]
    d2 = xy[l2.end] - xy[l2.start]
    c = abs(d1 @ d2) / max(np.linalg.norm(d1) * np.linalg.norm(d2), 1e-12)
    return float(np.arccos(min(1.0, c)))


def find_lines(dots: Dots, geometry: NWireGeometry, params: SegmentationParams) -> list[Line]:
    """Three-dot lines matching any pattern's spacing, brightest first."""
    xy, inten = dots.xy, dots.intensity
    k = len(xy)
    sp = params.spacing_mm_per_px
    lo, hi = np.radians(params.min_theta_deg), np.radians(params.max_theta_deg)
    collinear_px = params.collinear_max_distance_mm / sp
    two: dict[tuple[int, ...], Line] = {}
    for p in range(geometry.n_patterns):
        length = np.floor(geometry.end_offset_mm[p] / sp + 0.5)
        tol = np.floor(END_TOLERANCE_MM / sp + 0.5)
        for i in range(k - 1):
            for j in range(i + 1, k):
                dist = float(np.linalg.norm(xy[j] - xy[i]))
                if abs(dist - length) >= tol:
                    continue
                ang = float(np.arctan2(xy[j, 1] - xy[i, 1], xy[j, 0] - xy[i, 0]))
                if _accept_angle(ang, lo, hi) and (i, j) not in two:
                    two[(i, j)] = _make_line((i, j), xy, inten)
    three: dict[tuple[int, ...], Line] = {}
    for p in range(geometry.n_patterns):
        length = np.floor(geometry.middle_offset_mm[p] / sp + 0.5)
        tol = np.floor(MIDDLE_TOLERANCE_MM / sp + 0.5)
        for line in two.values():
            a, b = xy[line.start], xy[line.end]
            for m in range(k):
                if m in line.points:
                    continue
                if _point_line_distance(xy[m], a, b) > collinear_px:
                    continue
                if abs(float(np.linalg.norm(xy[m] - a)) - length) >= tol:
                    continue
                if (b - a) @ (xy[m] - a) < 0:
                    continue
                pts = tuple(sorted((*line.points, m)))
                if pts in three:
                    continue
                cand = _make_line(pts, xy, inten)
                if _accept_angle(_line_angle(cand, xy), lo, hi):
                    three[pts] = cand
    return sorted(three.values(), key=lambda ln: -ln.intensity)


def _pair_ok(l1: Line, l2: Line, xy: np.ndarray, geometry: NWireGeometry, params: SegmentationParams) -> bool:
    sp = params.spacing_mm_per_px
    tol = np.radians(params.angle_tolerance_deg)
    ang = _angle_between(l1, l2, xy)
    if ang < tol:
        err = params.max_line_pair_distance_error_percent / 100.0
        dmin = np.floor(geometry.plane_distance_range_mm[0] * (1 - err) / sp + 0.5)
        dmax = np.floor(geometry.plane_distance_range_mm[1] * (1 + err) / sp + 0.5)
        dist = _point_line_distance(xy[l1.start], xy[l2.start], xy[l2.end])
        if dist > dmax or dist < dmin:
            return False
        mid1 = (xy[l1.start] + xy[l1.end]) / 2
        mid2 = (xy[l2.start] + xy[l2.end]) / 2
        d1 = xy[l1.end] - xy[l1.start]
        d1 = d1 / max(np.linalg.norm(d1), 1e-12)
        shift = float(d1 @ (mid2 - mid1))
        return abs(shift) <= np.floor(params.max_line_shift_mm / sp + 0.5)
    amin = geometry.plane_angle_range_rad[0] - tol
    amax = geometry.plane_angle_range_rad[1] + tol
    return amin <= ang <= amax


def match_pattern(dots: Dots, geometry: NWireGeometry, params: SegmentationParams) -> np.ndarray | None:
    """Labelled dots of the whole phantom, or None when no valid line combination exists.

    Returns
    -------
    np.ndarray or None
        ``(n, 3, 2)`` pixels: N-wire in PhantomDefinition order, wire 1..3, (u, v).
    """
    n = geometry.n_patterns
    xy = dots.xy
    lines = find_lines(dots, geometry, params)
    if len(lines) < n:
        return None
    for combo in itertools.combinations(range(len(lines)), n):
        chosen = [lines[i] for i in combo]
        if all(_pair_ok(a, b, xy, geometry, params) for a, b in itertools.combinations(chosen, 2)):
            chosen.sort(key=lambda ln: (xy[ln.start, 1] + xy[ln.end, 1]) / 2)
            out = np.zeros((n, 3, 2))
            for p, ln in enumerate(chosen):
                pts = sorted(ln.points, key=lambda i: -xy[i, 0])
                out[p] = xy[pts]
            return out
    return None
