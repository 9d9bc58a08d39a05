"""Triangle meshes: STL loading (binary and ASCII), primitives and the default linear-probe model.

All meshes are in metres. The probe frame {P} convention (DESIGN.md / common notes): origin at the centre of
the transducer face, x along the array (lateral), z out of the face into the tissue (axial), y = z cross x
(elevational); the handle extends towards -z.
"""

from __future__ import annotations

import dataclasses
import hashlib
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mlrecon.errors import UserError
from mlrecon.geometry.transforms import invert


@dataclasses.dataclass
class Mesh:
    """An indexed triangle mesh.

    Attributes
    ----------
    vertices : ndarray
        (N, 3) float64 vertex positions, metres.
    faces : ndarray
        (M, 3) int64 vertex indices per triangle, counter-clockwise seen from outside.
    face_colors : ndarray or None
        (M, 3) uint8 RGB per face, or None (the renderer then uses its default colour).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.face_colors is not None:
            self.face_colors = np.ascontiguousarray(self.face_colors, dtype=np.uint8).reshape(-1, 3)
            if len(self.face_colors) != len(self.faces):
                raise ValueError(f"{len(self.face_colors)} face colours for {len(self.faces)} faces")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError("mesh faces index vertices that do not exist")

    @property
    def triangles(self) -> np.ndarray:
        """(M, 3, 3) vertex positions of every triangle, metres."""
        return self.vertices[self.faces]

    def face_normals(self) -> np.ndarray:
        """(M, 3) unit outward normals (by the counter-clockwise winding); zero for degenerate faces."""
        tri = self.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    def transformed(self, T: np.ndarray) -> Mesh:
        """The mesh moved by the 4x4 transform ``T`` (new vertices = T @ old)."""
        T = np.asarray(T, float)
        v = self.vertices @ T[:3, :3].T + T[:3, 3]
        faces = self.faces if np.linalg.det(T[:3, :3]) > 0 else self.faces[:, ::-1]
        return Mesh(v, faces.copy(), None if self.face_colors is None else self.face_colors.copy())

    def with_color(self, rgb: Sequence[int]) -> Mesh:
        """A copy whose faces all have colour ``rgb``."""
        c = np.tile(np.asarray(rgb, np.uint8).reshape(1, 3), (len(self.faces), 1))
        return Mesh(self.vertices.copy(), self.faces.copy(), c)

    def sha256(self) -> str:
        """Content hash of vertices and faces (for cache keys and recording metadata)."""
        h = hashlib.sha256()
        h.update(self.vertices.astype("<f8").tobytes())
        h.update(self.faces.astype("<i8").tobytes())
        return h.hexdigest()


def merge(meshes: Sequence[Mesh]) -> Mesh:
    """Concatenate meshes into one (faces re-indexed; colours kept, grey where a part has none)."""
    verts, faces, colors = [], [], []
    offset = 0
    any_color = any(m.face_colors is not None for m in meshes)
    for m in meshes:
        verts.append(m.vertices)
        faces.append(m.faces + offset)
        offset += len(m.vertices)
        if any_color:
            colors.append(m.face_colors if m.face_colors is not None else np.full((len(m.faces), 3), 160))
    return Mesh(
        np.concatenate(verts) if verts else np.zeros((0, 3)),
        np.concatenate(faces) if faces else np.zeros((0, 3), np.int64),
        np.concatenate(colors).astype(np.uint8) if any_color else None,
    )


def bounding_box_dims(mesh: Mesh) -> np.ndarray:
    """(3,) axis-aligned bounding-box extents along x, y, z, metres (``d_M`` of the divergence threshold)."""
    if len(mesh.vertices) == 0:
        return np.zeros(3)
    return np.asarray(mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0), float)


# ---------------------------------------------------------------------------------------------------------
# STL
# ---------------------------------------------------------------------------------------------------------

_STL_DTYPE = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])


def _weld(tri: np.ndarray, decimals: int = 9) -> Mesh:
    """Triangle soup (M, 3, 3) -> indexed mesh, merging vertices equal to ``decimals`` places."""
    flat = tri.reshape(-1, 3)
    key = np.round(flat, decimals)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    # first: index of the first original coordinate of each welded vertex (not the rounded one).
    return Mesh(flat[first], inverse.reshape(-1, 3))


def _looks_ascii(data: bytes) -> bool:
    if not data[:5].lower() == b"solid":
        return False
    if len(data) >= 84:
        n = struct.unpack("<I", data[80:84])[0]
        if 84 + 50 * n == len(data):
            return False  # a binary STL whose header happens to start with "solid"
    return b"facet" in data[:4096].lower() or len(data) < 84


def load_stl(path: str | Path, scale: float = 1e-3) -> Mesh:
    """Read a binary or ASCII STL file.

    Parameters
    ----------
    path : path
        The STL file.
    scale : float
        Factor from file units to metres; STL files (PLUS, CAD) are usually in millimetres, hence 1e-3.

    Returns
    -------
    Mesh
        Welded indexed mesh in metres.

    Raises
    ------
    UserError
        The file is missing, truncated or not STL.
    """
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such STL file")
    data = p.read_bytes()
    if _looks_ascii(data):
        text = data.decode("ascii", errors="replace").split()
        vals = [text[i + 1 : i + 4] for i, tok in enumerate(text) if tok.lower() == "vertex"]
        try:
            v = np.array(vals, dtype=np.float64)
        except ValueError:
            raise UserError(f"{p}: ASCII STL has a vertex line that is not three numbers") from None
        if len(v) == 0 or len(v) % 3:
            raise UserError(f"{p}: ASCII STL has {len(v)} vertices, expected a positive multiple of 3")
        tri = v.reshape(-1, 3, 3)
    else:
        if len(data) < 84:
            raise UserError(f"{p}: {len(data)} bytes is too short for a binary STL (84-byte header)")
        n = struct.unpack("<I", data[80:84])[0]
        if n == 0 or len(data) < 84 + 50 * n:
            raise UserError(f"{p}: binary STL declares {n} triangles but holds {(len(data) - 84) // 50}")
        rec = np.frombuffer(data, dtype=_STL_DTYPE, count=n, offset=84)
        tri = rec["v"].astype(np.float64)
    if not np.all(np.isfinite(tri)):
        raise UserError(f"{p}: STL has non-finite vertex coordinates")
    return _weld(tri * float(scale))


def check_probe_extent(mesh: Mesh, path: str | Path, lo_m: float = 0.02, hi_m: float = 1.0) -> None:
    """Raise :class:`UserError` naming ``path`` unless the mesh's longest extent is ``lo_m``-``hi_m``
    metres: an ultrasound probe is 2-100 cm long, so anything else is an STL in other units (read as
    millimetres) or not a probe."""
    ext = float(bounding_box_dims(mesh).max()) if len(mesh.vertices) else 0.0
    if not lo_m <= ext <= hi_m:
        hint = " (an STL in metres? scale it by 1000)" if ext < lo_m else " (an STL in micrometres?)"
        raise UserError(
            f"{path}: the probe mesh is {ext * 1e3:.3g} mm long, read as millimetres; expected a probe "
            f"{lo_m * 1e3:.0f}-{hi_m * 1e3:.0f} mm long{hint}"
        )


def save_stl(path: str | Path, mesh: Mesh, scale: float = 1e3, ascii: bool = False) -> None:
    """Write ``mesh`` as STL, multiplying coordinates by ``scale`` (metres -> mm by default)."""
    tri = mesh.triangles * scale
    n = mesh.face_normals()
    if ascii:
        lines = ["solid mlrecon"]
        for t, nn in zip(tri, n, strict=True):
            lines.append(f"  facet normal {nn[0]:.6e} {nn[1]:.6e} {nn[2]:.6e}")
            lines.append("    outer loop")
            lines.extend(f"      vertex {x:.9e} {y:.9e} {z:.9e}" for x, y, z in t)
            lines.append("    endloop")
            lines.append("  endfacet")
        lines.append("endsolid mlrecon")
        Path(path).write_text("\n".join(lines) + "\n")
        return
    rec = np.zeros(len(tri), dtype=_STL_DTYPE)
    rec["normal"] = n
    rec["v"] = tri
    header = b"mlrecon binary STL".ljust(80, b" ")
    Path(path).write_bytes(header + struct.pack("<I", len(tri)) + rec.tobytes())


# ---------------------------------------------------------------------------------------------------------
# Primitives
# ---------------------------------------------------------------------------------------------------------


def make_box(size: Sequence[float], center: Sequence[float] = (0.0, 0.0, 0.0)) -> Mesh:
    """Axis-aligned box with extents ``size`` (3,) metres centred at ``center`` (12 outward triangles)."""
    sx, sy, sz = (0.5 * float(s) for s in size)
    v = np.array([[x, y, z] for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)], float) + np.asarray(
        center, float
    )
    # vertex index = x_bit + 2*y_bit + 4*z_bit
    f = [
        (0, 2, 1), (1, 2, 3),  # -z
        (4, 5, 6), (5, 7, 6),  # +z
        (0, 1, 4), (1, 5, 4),  # -y
        (2, 6, 3), (3, 6, 7),  # +y
        (0, 4, 2), (2, 4, 6),  # -x
        (1, 3, 5), (3, 7, 5),  # +x
    ]  # fmt: skip
    return Mesh(v, np.array(f))


def make_frustum(
    bottom: Sequence[float], top: Sequence[float], z0: float, z1: float, segments: int = 0
) -> Mesh:
    """A closed prism between two axis-aligned rectangles or ellipses stacked along z.

    Parameters
    ----------
    bottom, top : (2,) float
        Full x and y extents of the section at ``z0`` and at ``z1``, metres.
    z0, z1 : float
        z of the two sections, metres, ``z0 < z1``.
    segments : int
        0 for a rectangular section, else the number of segments of an elliptical section.
    """
    if segments == 0:
        ang = np.array([-0.75, -0.25, 0.25, 0.75]) * np.pi
        ring = np.stack([np.sign(np.cos(ang)), np.sign(np.sin(ang))], axis=1) * 0.5
    else:
        ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang)], axis=1) * 0.5
    n = len(ring)
    b = np.column_stack([ring * np.asarray(bottom, float), np.full(n, z0)])
    t = np.column_stack([ring * np.asarray(top, float), np.full(n, z1)])
    v = np.vstack([b, t, [[0, 0, z0]], [[0, 0, z1]]])
    i = np.arange(n)
    j = (i + 1) % n
    cb, ct = 2 * n, 2 * n + 1
    sides = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
    caps = np.concatenate([np.stack([np.full(n, cb), j, i], 1), np.stack([np.full(n, ct), n + i, n + j], 1)])
    return Mesh(v, np.concatenate([sides, caps]))


def make_cylinder(radius: float, z0: float, z1: float, segments: int = 24) -> Mesh:
    """Closed cylinder of ``radius`` metres along z from ``z0`` to ``z1``."""
    d = 2 * radius
    return make_frustum((d, d), (d, d), z0, z1, segments)


def make_grid(heights: np.ndarray, x: np.ndarray, y: np.ndarray) -> Mesh:
    """Height field z = heights[j, i] at (x[i], y[j]) as a triangle mesh facing +z, metres."""
    X, Y = np.meshgrid(x, y)
    v = np.column_stack([X.ravel(), Y.ravel(), np.asarray(heights, float).ravel()])
    nx = len(x)
    jj, ii = np.meshgrid(np.arange(len(y) - 1), np.arange(nx - 1), indexing="ij")
    a = (jj * nx + ii).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + nx + 1], 1), np.stack([a, a + nx + 1, a + nx], 1)])
    return Mesh(v, f)


def make_linear_probe(
    face_width: float = 0.046,
    face_thickness: float = 0.020,
    head_length: float = 0.032,
    handle_length: float = 0.095,
    cable_length: float = 0.030,
) -> Mesh:
    """The project's default linear ultrasound probe, in the probe frame {P}, metres.

    Shaped like a common 38-40 mm linear-array probe (about 46 x 20 mm head, 157 mm long): a head whose
    lens (the transducer face, centred at the origin, normal +z) is slightly narrower than the shell, a
    handle tapering towards -z, a cable strain relief, and an orientation ridge on the +x side of the head
    that breaks the 180-degree symmetry about z (as the notch of a real probe does).

    Parameters
    ----------
    face_width, face_thickness : float
        Head extents along x (array) and y (elevation), metres.
    head_length, handle_length, cable_length : float
        Lengths of the three parts along -z, metres.

    Returns
    -------
    Mesh
        Probe mesh with per-face colours (dark grey shell, lighter lens, black cable).
    """
    lens_depth = 0.002
    lens = make_frustum(
        (face_width * 0.86, face_thickness * 0.62),
        (face_width * 0.9, face_thickness * 0.7),
        -lens_depth,
        0.0,
        0,
    ).with_color((140, 140, 132))
    head = make_frustum(
        (face_width * 0.82, face_thickness * 0.85),
        (face_width, face_thickness),
        -head_length,
        -lens_depth,
        0,
    ).with_color((70, 72, 78))
    z_h0 = -head_length - handle_length
    handle = make_frustum(
        (face_width * 0.48, face_thickness * 0.95),
        (face_width * 0.82, face_thickness * 0.85),
        z_h0,
        -head_length,
        16,
    ).with_color((78, 80, 86))
    cable = make_cylinder(0.0055, z_h0 - cable_length, z_h0 + 0.002, 16).with_color((25, 25, 25))
    ridge = make_box((0.004, 0.006, 0.012), (face_width * 0.5 + 0.0015, 0.0, -0.012)).with_color(
        (200, 60, 40)
    )
    return merge([lens, head, handle, cable, ridge])


def make_convex_probe(
    face_width: float = 0.062,
    face_thickness: float = 0.024,
    radius: float = 0.06,
    notch: bool = True,
) -> Mesh:
    """A convex-array probe unlike the default one, in {P}, metres, without colours (as an STL has none).

    A lens curved along x (the array) with ``radius``, its apex at the origin and normal +z; a rectangular
    head, an elliptical handle towards -z, a cable; and, with ``notch``, a 3 x 8 x 10 mm notch on the +x
    side of the head, the only part that breaks the half-turn symmetry about z. For checking the chain on
    another probe (``scripts/convex_probe_stl.py``) and the probe-frame rule on a curved face.
    """
    x = np.linspace(-face_width / 2, face_width / 2, 25)
    y = np.linspace(-face_thickness / 2, face_thickness / 2, 7)
    X, _ = np.meshgrid(x, y)
    lens = make_grid(np.sqrt(radius**2 - X**2) - radius, x, y)
    sag = radius - float(np.sqrt(radius**2 - (face_width / 2) ** 2))
    w, t = face_width * 0.97, face_thickness
    head = make_frustum((w, t), (w * 1.1, t * 1.12), -sag - 0.035, -sag, 0)
    handle = make_frustum((w * 0.5, t), (w * 0.73, t * 1.17), -sag - 0.135, -sag - 0.035, 20)
    cable = make_cylinder(0.006, -sag - 0.165, -sag - 0.133, 16)
    parts = [lens, head, handle, cable]
    if notch:
        parts.append(make_box((0.003, 0.008, 0.010), (w * 0.55 + 0.0015, 0.0, -sag - 0.012)))
    return merge(parts)


# ---------------------------------------------------------------------------------------------------------
# Probe frame of an arbitrary mesh
# ---------------------------------------------------------------------------------------------------------


def probe_frame_from_mesh(mesh: Mesh, end_fraction: float = 0.15) -> np.ndarray:
    """Estimate T_M_P, the probe frame {P} in the mesh's own coordinates, from the shape alone.

    The rule (documented in docs/simulator.md) assumes only that a probe is elongated and that its head is
    wider than its handle end:

    1. The long axis is the principal axis of largest spread of the surface area (area-weighted PCA of the
       triangle centroids).
    2. The transducer face is at the end of that axis whose end slab (the last ``end_fraction`` of the
       length) has the larger lateral extent; +z of {P} points from the mesh out through that end.
    3. The array (x) is the principal axis of largest extent within that end slab, orthogonal to z; its sign
       is the side towards which the surface area is skewed (positive third moment), which for the default
       probe is the side of its orientation ridge.
    4. The origin is the centre of the face: the slab's extent centre in x and y, at the mesh's extreme
       along z.
    5. z and the origin are then moved onto the axis of the best half turn (:func:`half_turn_axis`): the
       small parts that break a probe's symmetry (a notch, a ridge) tilt and shift the axis of steps 1-4
       (0.7 deg and 1.3 mm for a convex probe with a 3 mm notch), and the 180-degree twin of a pose, a
       half turn about z of {P}, must map the rest of the probe onto itself. The origin is where that axis
       leaves the face. A fit that moves the axis by more than 10 deg or 5 mm is not trusted (steps 1-4
       stand).

    Parameters
    ----------
    mesh : Mesh
        Any closed or open probe surface, metres.
    end_fraction : float
        Fraction of the length taken as each end slab.

    Returns
    -------
    ndarray
        (4, 4) rigid T_M_P; ``mesh.transformed(invert(T_M_P))`` is the mesh in {P}.
    """
    key = (mesh.sha256(), float(end_fraction))
    if key not in _PROBE_FRAMES:  # every stage of a chain asks, at set-up, of the same mesh
        _PROBE_FRAMES[key] = _probe_frame(mesh, end_fraction)
    return _PROBE_FRAMES[key].copy()


_PROBE_FRAMES: dict[tuple[str, float], np.ndarray] = {}


def _probe_frame(mesh: Mesh, end_fraction: float) -> np.ndarray:
    tri = mesh.triangles
    if len(tri) == 0:
        raise UserError("the probe mesh has no triangles")
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cen = tri.mean(axis=1)
    w = area / max(area.sum(), 1e-30)
    mu = (w[:, None] * cen).sum(0)
    c = cen - mu
    cov = (w[:, None, None] * c[:, :, None] * c[:, None, :]).sum(0)
    _, vecs = np.linalg.eigh(cov)
    axis = vecs[:, 2]
    v = mesh.vertices
    s = (v - mu) @ axis
    lo, hi = s.min(), s.max()
    length = hi - lo
    if length <= 0:
        raise UserError("the probe mesh is degenerate (zero length)")

    def lateral_extent(sel: np.ndarray) -> float:
        pts = v[sel] - mu
        pts = pts - np.outer(pts @ axis, axis)
        return float(np.linalg.norm(pts.max(0) - pts.min(0)))

    low_sel = s <= lo + end_fraction * length
    high_sel = s >= hi - end_fraction * length
    z = axis if lateral_extent(high_sel) >= lateral_extent(low_sel) else -axis
    sel = high_sel if z is axis else low_sel
    # Refine z as the mean normal of the face: triangles near the extreme that face outwards along z.
    tip = (cen - mu) @ z
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    nz = n @ z
    n = n * np.where(nz < 0, -1.0, 1.0)[:, None]  # sign-agnostic: STL windings are not always consistent
    nn = np.linalg.norm(n, axis=1)
    near = (tip >= tip.max() - 0.03 * length) & (np.abs(nz) > 0.7 * np.maximum(nn, 1e-30))
    if near.any():
        zr = n[near].sum(0)
        z = zr / np.linalg.norm(zr)
    # Array direction: largest spread of the face slab orthogonal to z.
    pts = v[sel] - mu
    pts = pts - np.outer(pts @ z, z)
    cs = pts - pts.mean(0)
    _, pv = np.linalg.eigh(cs.T @ cs)
    x = pv[:, 2] - (pv[:, 2] @ z) * z
    x /= np.linalg.norm(x)
    # Sign of x: the side towards which the surface area is skewed (the orientation mark of the default
    # probe); a shape-intrinsic choice, so it does not depend on how the mesh happens to be posed.
    if float(np.sum(area * ((cen - mu) @ x) ** 3)) < 0:
        x = -x
    y = np.cross(z, x)
    # Face centre: extent centre in x and y of the vertices within 2 % of the length of the extreme.
    d = v - mu
    top = d @ z
    face = top >= top.max() - 0.02 * length
    px, py = d[face] @ x, d[face] @ y
    origin = mu + 0.5 * (px.max() + px.min()) * x + 0.5 * (py.max() + py.min()) * y + top.max() * z
    axis_fit = half_turn_axis(mesh, origin, z, max_turn_rad=np.deg2rad(10.0), max_shift_m=0.005)
    if axis_fit is not None:
        # The face centre is where the symmetry axis leaves the face; x keeps its side.
        c, z = axis_fit
        x = x - (x @ z) * z
        x /= np.linalg.norm(x)
        origin = c + float(((v - c) @ z).max()) * z
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = origin
    return T


def sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points drawn uniformly by area on the mesh's surface: (n, 3) points, metres, and (n,) the index
    of the face each lies on. The mesh must have a positive area."""
    tri = mesh.triangles
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    i = rng.choice(len(tri), n, p=area / area.sum())
    s, r = np.sqrt(rng.random(n)), rng.random(n)
    p = tri[i, 0] * (1 - s)[:, None] + tri[i, 1] * (s * (1 - r))[:, None] + tri[i, 2] * (s * r)[:, None]
    return p, i


def half_turn_axis(
    mesh: Mesh,
    point: np.ndarray,
    direction: np.ndarray,
    *,
    n_samples: int = 20000,
    inlier_m: float = 0.001,
    max_turn_rad: float = 0.17,
    max_shift_m: float = 0.005,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The axis about which a half turn maps the mesh best onto itself, near a first guess.

    A linear probe is nearly symmetric under a half turn about its long axis; only small parts (a ridge, a
    notch, the cable exit) break it. The axis found from the shape's moments and extents is tilted and
    shifted by exactly those parts, so a half turn about it does not map the rest of the probe onto itself
    (the tracker's 180-degree twin test then compares the pose with a displaced copy of it). This fits the
    axis by trimmed point-to-plane alignment of the surface with its half-turned copy: the parts without a
    counterpart (over ``inlier_m`` from the surface after the turn) are left out.

    Parameters
    ----------
    mesh : Mesh
        The surface, metres.
    point, direction : ndarray
        (3,) a point on the first-guess axis and its (3,) direction.
    n_samples : int
        Surface points sampled by area (fixed ``seed``: the same mesh gives the same axis).
    inlier_m : float
        Residual (metres) beyond which a turned point has no counterpart.
    max_turn_rad, max_shift_m : float
        A fit that turns the axis or moves it farther than this from the first guess is not trusted.

    Returns
    -------
    (point, direction) : tuple of (3,) ndarray, or None
        A point on the fitted axis (the foot of ``point`` on it) and its unit direction, on the side of
        ``direction``; None where fewer than half the points have a counterpart or the fit left its bounds.
    """
    from scipy.spatial import cKDTree

    tri = mesh.triangles
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(nrm, axis=1)
    if len(tri) == 0 or area.sum() <= 0:
        return None
    P, i = sample_surface(mesh, n_samples, np.random.default_rng(seed))
    N = nrm[i] / np.maximum(2 * area[i], 1e-30)[:, None]
    tree = cKDTree(P)
    c0, a0 = np.asarray(point, float), np.asarray(direction, float) / np.linalg.norm(direction)
    # Two directions perpendicular to the first guess span the axis' tilt and shift.
    e1 = np.cross(a0, [1.0, 0.0, 0.0] if abs(a0[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a0, e1)

    def axis(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = a0 + q[0] * e1 + q[1] * e2
        return c0 + q[2] * e1 + q[3] * e2, a / np.linalg.norm(a)

    def turned(q: np.ndarray) -> np.ndarray:
        c, a = axis(q)
        return c + (P - c) @ (2.0 * np.outer(a, a) - np.eye(3))

    q = np.zeros(4)
    h = np.array([1e-4, 1e-4, 1e-5, 1e-5])
    # The inlier band narrows once the axis is close: near edges a turned point's nearest sample may lie on
    # the neighbouring facet, and those pairs would bias the last digits.
    for band in (inlier_m, 0.1 * inlier_m, 0.01 * inlier_m):
        for _ in range(15):
            Q = turned(q)
            _, j = tree.query(Q)
            res = np.einsum("ij,ij->i", N[j], Q - P[j])
            keep = np.abs(res) < band
            if keep.mean() < (0.5 if band == inlier_m else 0.25):
                return None
            # Gauss-Newton on the four axis parameters, derivatives by central differences.
            J = np.empty((int(keep.sum()), 4))
            for k in range(4):
                dq = np.zeros(4)
                dq[k] = h[k]
                Qp, Qm = turned(q + dq)[keep], turned(q - dq)[keep]
                J[:, k] = np.einsum("ij,ij->i", N[j[keep]], Qp - Qm) / (2 * h[k])
            step = np.linalg.lstsq(J, -res[keep], rcond=None)[0]
            q = q + step
            if np.all(np.abs(step) < [1e-8, 1e-8, 1e-9, 1e-9]):
                break
    c, a = axis(q)
    c = c + ((c0 - c) @ a) * a  # the foot of the first guess' point on the fitted axis
    if np.arccos(np.clip(a @ a0, -1.0, 1.0)) > max_turn_rad or np.linalg.norm(c - c0) > max_shift_m:
        return None
    return c, a


def load_probe_stl(path: str | Path, frame: str = "auto") -> Mesh:
    """A probe STL (millimetres) in {P}, metres: moved there by :func:`probe_frame_from_mesh` (``frame``
    "auto") or taken as it is ("as-is": the file is already in probe coordinates). The one reading of a
    probe file that the simulator and the tracking chain share.

    Raises
    ------
    UserError
        The file is not a readable STL, or its size is not a probe's (:func:`check_probe_extent`).
    """
    mesh = load_stl(path)
    check_probe_extent(mesh, path)
    if frame == "as-is":
        return mesh
    return mesh.transformed(invert(probe_frame_from_mesh(mesh)))


def face_width_of(mesh_in_P: Mesh, depth: float = 0.003) -> float:
    """Extent along x of the part of a probe mesh (in {P}) within ``depth`` metres of its face, metres."""
    v = mesh_in_P.vertices
    sel = v[:, 2] >= v[:, 2].max() - depth
    return float(v[sel, 0].max() - v[sel, 0].min())
