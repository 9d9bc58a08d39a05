"""Phantoms A, B and C as analytic label fields (and label volumes sampled from them).

The phantom frame {Ph}: x along the length, y across, z up; the bottom of the phantom is the plane z = 0
and its footprint is centred on the origin. Labels (uint8):

====  ==================================================================================
0     background: air outside the phantom (no echo, and no acoustic coupling beyond it)
1     tissue (the phantom's background material)
2     lesion (ellipsoidal inclusion, hypo- or hyperechoic)
3     vessel lumen (cylinder, anechoic)
4     water (coupling medium of the N-wire and water-tank scenes)
5     reflector (an N-wire, a water-tank bottom)
====  ==================================================================================

The label of a point is computed analytically, so the truth label slice of a B-mode frame and the truth
label volume are samples of one function at the pixel or voxel centres.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from mlrecon.errors import UserError
from mlrecon.geometry.transforms import so3_exp
from mlrecon.render.mesh import Mesh, make_box, make_grid, merge
from mlrecon.runtime.messages import Volume
from mlrecon.sim.surface import DomeSurface, FlatSurface, Surface

BACKGROUND, TISSUE, LESION, VESSEL, WATER, REFLECTOR = 0, 1, 2, 3, 4, 5
LABEL_NAMES = {0: "background", 1: "tissue", 2: "lesion", 3: "vessel", 4: "water", 5: "reflector"}
PHANTOMS = ("A", "B", "C")


@dataclasses.dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoidal lesion: centre (3,) m, semi-axes (3,) m, rotation (3, 3), echogenicity (x tissue)."""

    center: np.ndarray
    radii: np.ndarray
    R: np.ndarray
    echo: float
    label: int = LESION

    def contains(self, p: np.ndarray) -> np.ndarray:
        q = (p - self.center) @ self.R / self.radii
        return np.sum(q * q, axis=-1) <= 1.0

    def bounds(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (lo, hi) of the ellipsoid, metres (``lo, hi`` of the phantom are unused)."""
        r = float(np.max(self.radii))
        return self.center - r, self.center + r


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """A straight vessel: a point (3,) m, unit direction (3,), radius m, running through the phantom."""

    point: np.ndarray
    direction: np.ndarray
    radius: float
    echo: float = 0.0
    label: int = VESSEL

    def contains(self, p: np.ndarray) -> np.ndarray:
        d = p - self.point
        along = d @ self.direction
        perp = d - along[..., None] * self.direction
        return np.sum(perp * perp, axis=-1) <= self.radius**2

    def bounds(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of the part of the vessel inside the box [lo, hi], metres."""
        k = int(np.argmax(np.abs(self.direction)))
        t = (np.array([lo[k], hi[k]]) - self.point[k]) / self.direction[k]
        ends = self.point + t[:, None] * self.direction
        r = self.radius / max(abs(float(self.direction[k])), 1e-6)
        return np.maximum(ends.min(0) - r, lo), np.minimum(ends.max(0) + r, hi)


Inclusion = Ellipsoid | Cylinder


@dataclasses.dataclass
class Phantom:
    """A phantom: a surface over a footprint, filled with tissue, holding inclusions.

    Attributes
    ----------
    name : str
        ``"A"``, ``"B"`` or ``"C"``.
    surface : FlatSurface or DomeSurface
        Top surface, {Ph}.
    inclusions : list
        Lesions and vessels, {Ph}; later ones win where they overlap.
    tissue_echo : float
        Relative echogenicity of the background tissue (1.0).
    color : (3,) int
        Colour of the phantom for the camera.
    """

    name: str
    surface: Surface
    inclusions: list[Inclusion]
    tissue_echo: float = 1.0
    color: tuple[int, int, int] = (205, 190, 170)

    @property
    def size(self) -> np.ndarray:
        """(3,) bounding extents, metres."""
        s = self.surface
        top = s.dome + s.base if isinstance(s, DomeSurface) else s.height
        return np.array([s.size_x, s.size_y, top])

    def labels_at(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Labels and instance ids at points.

        Parameters
        ----------
        p : ndarray
            (..., 3) points in {Ph}, metres.

        Returns
        -------
        labels : ndarray
            (...) uint8 labels (see the module table).
        instance : ndarray
            (...) int16: -1 outside, 0 tissue, 1 + index into ``inclusions`` inside an inclusion.
        """
        p = np.asarray(p, float)
        hx, hy = self.surface.half_extent
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        inside = (np.abs(x) <= hx) & (np.abs(y) <= hy) & (z >= 0) & (z <= self.surface.height_at(x, y))
        labels = np.where(inside, TISSUE, BACKGROUND).astype(np.uint8)
        inst = np.where(inside, 0, -1).astype(np.int16)
        flat = p.reshape(-1, 3)
        if len(flat) == 0:
            return labels, inst
        lo_p, hi_p = flat.min(0), flat.max(0)
        lo_box = np.array([-hx, -hy, 0.0])
        hi_box = np.array([hx, hy, float(self.size[2])])
        for i, inc in enumerate(self.inclusions):
            lo, hi = inc.bounds(lo_box, hi_box)
            if np.any(hi < lo_p) or np.any(lo > hi_p):
                continue  # the points' box misses this inclusion
            m = inside & inc.contains(p)
            labels[m] = inc.label
            inst[m] = i + 1
        return labels, inst

    def echo_table(self) -> np.ndarray:
        """(1 + n_inclusions,) echogenicity by instance id (index 0 = tissue)."""
        return np.array([self.tissue_echo] + [inc.echo for inc in self.inclusions], float)

    def label_volume(self, spacing: float = 0.0005) -> Volume:
        """Sample the labels on a regular grid covering the phantom.

        Parameters
        ----------
        spacing : float
            Isotropic voxel size, metres.

        Returns
        -------
        Volume
            (Z, Y, X) uint8 labels in {Ph} (``frame_id="phantom"``), origin at the centre of voxel 0.
        """
        size = self.size
        n = np.maximum(np.ceil(size / spacing).astype(int), 1)
        origin = np.array([-0.5 * size[0], -0.5 * size[1], 0.0]) + 0.5 * spacing
        xs = origin[0] + spacing * np.arange(n[0])
        ys = origin[1] + spacing * np.arange(n[1])
        zs = origin[2] + spacing * np.arange(n[2])
        X, Y = np.meshgrid(xs, ys)
        top = self.surface.height_at(X, Y)  # (ny, nx)
        vol = np.where(zs[:, None, None] <= top[None], TISSUE, BACKGROUND).astype(np.uint8)
        box_lo, box_hi = origin - spacing, origin + spacing * n
        for inc in self.inclusions:
            lo, hi = inc.bounds(box_lo, box_hi)
            ix = np.nonzero((xs >= lo[0]) & (xs <= hi[0]))[0]
            iy = np.nonzero((ys >= lo[1]) & (ys <= hi[1]))[0]
            iz = np.nonzero((zs >= lo[2]) & (zs <= hi[2]))[0]
            if len(ix) == 0 or len(iy) == 0 or len(iz) == 0:
                continue
            sub = np.stack(np.meshgrid(xs[ix], ys[iy], zs[iz], indexing="ij"), axis=-1)  # (x, y, z, 3)
            m = inc.contains(sub).transpose(2, 1, 0)  # (z, y, x)
            blk = vol[iz[0] : iz[-1] + 1, iy[0] : iy[-1] + 1, ix[0] : ix[-1] + 1]
            blk[m & (blk != BACKGROUND)] = inc.label
        return Volume(vol, np.full(3, spacing), origin, np.eye(3), "phantom")

    def mesh(self) -> Mesh:
        """Surface mesh of the phantom for the camera, {Ph}, metres (with face colours)."""
        s = self.surface
        if isinstance(s, FlatSurface):
            return make_box((s.size_x, s.size_y, s.height), (0, 0, 0.5 * s.height)).with_color(self.color)
        hx, hy = s.half_extent
        xs = np.linspace(-hx, hx, 57)
        ys = np.linspace(-hy, hy, 41)
        X, Y = np.meshgrid(xs, ys)
        top = make_grid(s.height_at(X, Y), xs, ys).with_color(self.color)
        base = make_box((2 * hx, 2 * hy, s.base), (0, 0, 0.5 * s.base - 1e-4)).with_color(self.color)
        return merge([top, base])


def _rot(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    w = rng.normal(size=3)
    w *= np.deg2rad(rng.uniform(0, max_deg)) / max(float(np.linalg.norm(w)), 1e-12)
    return so3_exp(w)


def _lesions(
    rng: np.random.Generator, surface: Surface, n: int, x_range: float, y_range: float, depth: Sequence[float]
) -> list[Inclusion]:
    """``n`` lesions spread along x (so that one sweep crosses all), alternately hypo- and hyperechoic."""
    out: list[Inclusion] = []
    xs = np.linspace(-x_range, x_range, n) + rng.uniform(-0.004, 0.004, n)
    for i, x in enumerate(xs):
        y = (0.35 if i % 2 else -0.35) * y_range + rng.uniform(-0.006, 0.006)
        r = rng.uniform(0.003, 0.008, 3)
        d = rng.uniform(depth[0], depth[1]) + r.max()
        z = float(surface.height_at(np.array(x), np.array(y))) - d
        echo = 0.3 if i % 2 == 0 else 2.2
        out.append(Ellipsoid(np.array([x, y, z]), r, _rot(rng, 45), echo))
    return out


def make_phantom(name: str, seed: int = 0) -> Phantom:
    """Phantom ``"A"`` (rectangular, 8 lesions), ``"B"`` (rectangular, 4 vessels) or ``"C"`` (breast-shaped
    dome, 4 lesions). The inclusions' sizes and places are drawn from ``seed`` (the same seed gives the same
    phantom)."""
    rng = np.random.default_rng([seed, ord(name[:1] or "?")])
    if name == "A":
        s: Surface = FlatSurface(0.28, 0.14, 0.06)
        return Phantom("A", s, _lesions(rng, s, 8, 0.10, 0.05, (0.008, 0.025)))
    if name == "B":
        s = FlatSurface(0.28, 0.14, 0.06)
        vessels: list[Inclusion] = []
        for i, y in enumerate((-0.035, -0.012, 0.012, 0.035)):
            radius = rng.uniform(0.002, 0.004)
            depth = rng.uniform(0.012, 0.03)
            ang = np.deg2rad(rng.uniform(-8, 8))
            incl = np.deg2rad(rng.uniform(-4, 4))
            d = np.array([np.cos(ang) * np.cos(incl), np.sin(ang) * np.cos(incl), np.sin(incl)])
            vessels.append(
                Cylinder(np.array([0.0, y + 0.002 * i, s.height - depth]), d / np.linalg.norm(d), radius)
            )
        return Phantom("B", s, vessels, color=(190, 200, 205))
    if name == "C":
        dome = DomeSurface()
        return Phantom("C", dome, _lesions(rng, dome, 4, 0.06, 0.07, (0.008, 0.02)), color=(222, 196, 180))
    raise UserError(f"phantom {name!r} is not one of {', '.join(PHANTOMS)}")
