"""A minimal RGB-D scene of a probe held over a box phantom on a table, for the tracking chain's own tests
and quick benches (independent of the full simulator): the probe face rests on the phantom top, a
skin-coloured box stands in for the hand on the handle, depth gets Gaussian noise and 1 mm quantisation.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from mlrecon.geometry.transforms import invert, look_at, make_T, so3_exp
from mlrecon.render.mesh import Mesh, make_box, make_linear_probe
from mlrecon.render.rasterizer import render_scene
from mlrecon.track.projection import project

PHANTOM_TOP_M = 0.06


@dataclasses.dataclass
class Frame:
    """One synthetic frame: color (H, W, 3) uint8, depth (H, W) float32 m, probe mask (H, W) bool and the
    true pose T_C_P (4, 4)."""

    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    T_C_P: np.ndarray


class TestScene:
    """Camera 0.5 m from a phantom on a table, looking down at about 45 degrees.

    Parameters
    ----------
    probe : Mesh, optional
        The probe in {P} (default :func:`make_linear_probe`).
    width, height : int
        Image size, pixels.
    depth_noise_m : float
        Gaussian depth noise std, metres.
    hand : bool
        Draw the hand box on the handle.
    """

    __test__ = False  # not a pytest class

    def __init__(
        self,
        probe: Mesh | None = None,
        width: int = 640,
        height: int = 480,
        depth_noise_m: float = 0.001,
        hand: bool = True,
    ) -> None:
        self.probe = probe or make_linear_probe()
        self.width, self.height = width, height
        f = 0.5 * width / np.tan(np.radians(29.2))
        self.K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
        self.T_C_W = invert(
            look_at(np.array([0.05, -0.35, 0.40]), np.array([0, 0, 0.05]), np.array([0, 0, 1.0]))
        )
        self.table = make_box((1.2, 1.2, 0.02), (0, 0, -0.01))
        self.phantom = make_box((0.28, 0.14, PHANTOM_TOP_M), (0, 0, PHANTOM_TOP_M / 2))
        vz = self.probe.vertices[:, 2]
        self.hand = make_box((0.09, 0.045, 0.05), (0, 0, 0.5 * (vz.min() + vz.max()) - 0.01))
        self.depth_noise_m = depth_noise_m
        self.with_hand = hand

    def probe_pose_W(self, x: float, y: float, tilt: np.ndarray | None = None) -> np.ndarray:
        """T_W_P of the probe face at (x, y) on the phantom top, pointing down, tilted by rotation vector."""
        R = np.diag([1.0, -1.0, -1.0]) @ so3_exp(np.zeros(3) if tilt is None else np.asarray(tilt, float))
        return make_T(R, np.array([x, y, PHANTOM_TOP_M]))

    def render(self, T_W_P: np.ndarray, rng: np.random.Generator, occluder: bool = False) -> Frame:
        """One frame with the probe at T_W_P; ``occluder`` puts a box between camera and probe."""
        T_C_P = self.T_C_W @ T_W_P
        items: list[tuple[Mesh, np.ndarray, tuple[int, int, int] | None]] = [
            (self.table, self.T_C_W, (150, 120, 90)),
            (self.phantom, self.T_C_W, (200, 190, 170)),
            (self.probe, T_C_P, None),
        ]
        if self.with_hand:
            items.append((self.hand, T_C_P, (220, 170, 140)))
        if occluder:
            c = T_C_P[:3, 3] * 0.6
            items.append((make_box((0.3, 0.3, 0.01)), make_T(np.eye(3), c), (90, 140, 200)))
        r = render_scene(items, self.K, self.width, self.height, background=(40, 40, 40))
        col = np.clip(r.color.astype(np.float64) + rng.normal(0, 2.0, r.color.shape), 0, 255).astype(np.uint8)
        d = r.depth.astype(np.float64)
        v = d > 0
        d[v] = np.round((d[v] + rng.normal(0, self.depth_noise_m, int(v.sum()))) * 1000.0) / 1000.0
        return Frame(col, d.astype(np.float32), r.object_id == 2, T_C_P)

    def sweep(self, n: int, rng: np.random.Generator, length_m: float = 0.12) -> list[np.ndarray]:
        """T_W_P of a linear sweep along the phantom's x with a slow tilt, ``n`` poses."""
        s = np.linspace(-0.5, 0.5, n)
        return [
            self.probe_pose_W(length_m * si, 0.01 * np.sin(3 * si), np.array([0.1 * si, 0.15, 0.05 * si]))
            for si in s
        ]


def cover_probe(
    f: Frame, K: np.ndarray, fraction: float, start: float = 0.0, rim: int = 4
) -> tuple[Frame, float]:
    """The frame with a band of the probe's pixels across its axis (and a 4-pixel rim) hidden behind a
    skin-coloured occluder 2 cm in front of the probe (a hand): ``fraction`` of the pixels, beginning
    ``start`` (a fraction of the pixels) from the handle's end; and the probe's visible fraction."""
    vv, uu = np.nonzero(f.mask)
    o = f.T_C_P[:3, 3]
    a = o - 0.1 * f.T_C_P[:3, 2]  # towards the handle

    def px(p: np.ndarray) -> np.ndarray:
        return project(K, p[None])[0]

    axis = (px(a) - px(o)) / np.linalg.norm(px(a) - px(o))
    s = (uu - px(o)[0]) * axis[0] + (vv - px(o)[1]) * axis[1]
    hide = np.zeros_like(f.mask)
    top = (s >= np.quantile(s, max(1.0 - fraction - start, 0.0))) & (s <= np.quantile(s, 1.0 - start))
    hide[vv[top], uu[top]] = True
    hide = ndimage.binary_dilation(hide, iterations=rim) & ndimage.binary_dilation(f.mask, iterations=rim)
    z = float(np.median(f.depth[f.mask]))
    color, depth = f.color.copy(), f.depth.copy()
    color[hide] = (214, 160, 128)
    depth[hide] = np.minimum(np.where(f.mask[hide], f.depth[hide], z), z) - 0.02
    return Frame(color, depth, f.mask & ~hide, f.T_C_P), float((f.mask & ~hide).sum() / f.mask.sum())
