"""A simple articulated hand holding the probe, and the object that covers it during an occlusion fault.

The hand is built in the probe frame {P} from the probe's own size (so it fits any probe mesh): a palm against
the +y (elevation) side of the handle, four fingers of three phalanges each wrapping round the +x edge to the
-y side, a thumb on the -x edge, and a forearm leaving towards -z and +y. Each joint's flexion is a parameter;
the simulator varies the grip slowly over time, so the hidden part of the probe changes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mlrecon.render.mesh import Mesh, make_box, make_cylinder, merge

SKIN = (214, 160, 128)


_UNIT = make_cylinder(1.0, 0.0, 1.0, 10)


def segments(p0: np.ndarray, p1: np.ndarray, radius: np.ndarray) -> Mesh:
    """Cylinders from points p0 to p1 (K, 3) with radii (K,), metres, as one mesh (ends extended by 0.3 r).

    Built by stretching and rotating one unit-cylinder template for all K segments at once.
    """
    p0, p1 = np.asarray(p0, float).reshape(-1, 3), np.asarray(p1, float).reshape(-1, 3)
    r = np.asarray(radius, float).reshape(-1)
    d = p1 - p0
    L = np.linalg.norm(d, axis=1)
    z = d / np.maximum(L, 1e-12)[:, None]
    a = np.where((np.abs(z[:, 0]) < 0.9)[:, None], np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    x = np.cross(a, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=2)  # (K, 3, 3) columns
    tv = _UNIT.vertices  # (n, 3), z in [0, 1]
    local = np.empty((len(r), len(tv), 3))
    local[:, :, 0] = tv[None, :, 0] * r[:, None]
    local[:, :, 1] = tv[None, :, 1] * r[:, None]
    local[:, :, 2] = tv[None, :, 2] * (L + 0.6 * r)[:, None] - 0.3 * r[:, None]
    v = np.einsum("kij,knj->kni", R, local) + p0[:, None, :]
    faces = _UNIT.faces[None] + (np.arange(len(r)) * len(tv))[:, None, None]
    return Mesh(v.reshape(-1, 3), faces.reshape(-1, 3))


def segment(p0: np.ndarray, p1: np.ndarray, radius: float) -> Mesh:
    """One cylinder of ``radius`` metres from point p0 to p1 (3,) (see :func:`segments`)."""
    return segments(np.asarray(p0)[None], np.asarray(p1)[None], np.array([radius]))


@dataclasses.dataclass(frozen=True)
class HandModel:
    """Geometry of the gripping hand, scaled to the probe.

    Attributes
    ----------
    handle_x, handle_y : float
        Half extents of the probe handle along x and y where it is held, metres.
    grip_z : float
        z (in {P}, negative) of the middle of the grip, metres.
    """

    handle_x: float
    handle_y: float
    grip_z: float

    @staticmethod
    def for_probe(mesh_in_P: Mesh) -> HandModel:
        """Fit the grip to a probe mesh in {P}: held at 45 % of its length from the face."""
        v = mesh_in_P.vertices
        zmin = float(v[:, 2].min())
        gz = 0.45 * zmin
        band = np.abs(v[:, 2] - gz) < 0.15 * abs(zmin) + 1e-6
        sel = v[band] if band.sum() >= 3 else v
        return HandModel(float(np.max(np.abs(sel[:, 0]))), float(np.max(np.abs(sel[:, 1]))), gz)

    def mesh(self, flex: np.ndarray) -> Mesh:
        """The hand in {P} for joint flexions ``flex`` (5, 3) radians (4 fingers + thumb, 3 joints each)."""
        hx, hy, gz = self.handle_x, self.handle_y, self.grip_z
        r = 0.0085
        palm = make_box((0.03, 0.024, 0.085), (hx + 0.012, hy + 0.012, gz - 0.005))
        a, b, rad = [], [], []
        lengths = (0.042, 0.026, 0.02)
        for i in range(4):
            z = gz + 0.027 - i * 0.018
            p = np.array([hx + 0.012, hy + 0.012, z])
            ang = -np.pi / 2  # start pointing towards -y along the +x side of the handle
            for j in range(3):
                ang -= flex[i, j]
                q = p + lengths[j] * (0.85 if i == 3 else 1.0) * np.array([np.cos(ang), np.sin(ang), 0.0])
                a.append(p)
                b.append(q)
                rad.append(r * (0.92 - 0.08 * j))
                p = q
        # Thumb on the -x side, pointing towards -y and up the handle a little.
        p = np.array([-hx + 0.004, hy + 0.014, gz + 0.015])
        ang = -np.pi / 2
        for j in range(2):
            ang += flex[4, j]
            q = p + 0.03 * np.array([0.3 * np.cos(ang), np.sin(ang), 0.25])
            a.append(p)
            b.append(q)
            rad.append(0.0095)
            p = q
        # Forearm: from the wrist (above the palm) away from the probe, nearly level with the phantom.
        wrist = np.array([hx * 0.4, hy + 0.02, gz - 0.05])
        a.append(wrist)
        b.append(wrist + np.array([0.03, 0.24, -0.07]))
        rad.append(0.026)
        parts = [palm, segments(np.array(a), np.array(b), np.array(rad))]
        return merge(parts).with_color(SKIN)


def grip_flexion(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 5, 3) joint flexions at times t (N,) s: a firm grip (about 80 deg per finger) that slowly
    changes by a few degrees, as a hand re-adjusts its hold."""
    t = np.asarray(t, float)
    base = np.array([[0.55, 0.5, 0.45]] * 4 + [[0.25, 0.25, 0.0]])
    f = rng.uniform(0.05, 0.3, (5, 3))
    ph = rng.uniform(0, 2 * np.pi, (5, 3))
    amp = np.deg2rad(6.0)
    return base[None] + amp * np.sin(2 * np.pi * f[None] * t[:, None, None] + ph[None])


def occluder_mesh() -> Mesh:
    """The object that covers the probe during an occlusion fault: a 240 x 300 mm sheet (a towel or the
    other hand's clipboard), 8 mm thick, in its own frame (centred, normal +z)."""
    return make_box((0.24, 0.30, 0.008)).with_color((60, 90, 150))
