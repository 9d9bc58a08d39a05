"""The freehand scene: a table, a phantom, the probe in a hand, an occluder, seen by the RGB-D camera.

World frame {W}: the table top is the plane z = 0, z up. The phantom stands on the table (its frame {Ph} has
its bottom at z = 0, a random yaw and offset). The camera looks down at the phantom from 0.55-0.75 m, tilted
20-40 degrees from the vertical, at a random azimuth. The static part (table, phantom) is rendered once;
each frame renders only the probe, the hand and (during an occlusion fault) the occluder, and z-merges them
over the static render.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from mlrecon.geometry.transforms import invert, look_at, make_T, so3_exp
from mlrecon.render.mesh import Mesh, make_box
from mlrecon.render.rasterizer import RenderResult, composite, render_scene
from mlrecon.sim.hand import HandModel, occluder_mesh
from mlrecon.sim.phantom import Phantom

TABLE, PHANTOM, PROBE, HAND, OCCLUDER = 0, 1, 2, 3, 4


@dataclasses.dataclass
class FrameRender:
    """One camera frame before sensor noise.

    Attributes
    ----------
    result : RenderResult
        Colour, depth, normals and object ids (``PROBE``, ``HAND``...) of the whole scene.
    probe_mask : ndarray
        (H, W) bool, the visible probe pixels.
    visible_fraction : float
        Visible probe pixels over the probe's pixels when nothing occludes it (0 if it is out of view).
    probe_pixels : int
        Pixels the probe would cover unoccluded.
    """

    result: RenderResult
    probe_mask: np.ndarray
    visible_fraction: float
    probe_pixels: int


class FreehandScene:
    """Camera, table, phantom, probe and hand, with the static part rendered once.

    Parameters
    ----------
    phantom : Phantom
    probe_mesh : Mesh
        Probe in {P}, metres.
    K : ndarray
        (3, 3) intrinsics at ``width`` x ``height``.
    width, height : int
    rng : numpy.random.Generator
        Draws the camera placement, the phantom's place on the table and the table texture.
    """

    def __init__(
        self,
        phantom: Phantom,
        probe_mesh: Mesh,
        K: np.ndarray,
        width: int,
        height: int,
        rng: np.random.Generator,
    ) -> None:
        self.phantom = phantom
        self.probe_mesh = probe_mesh
        self.hand = HandModel.for_probe(probe_mesh)
        self.occluder = occluder_mesh()
        self.K = np.asarray(K, float)
        self.width, self.height = int(width), int(height)
        yaw = rng.uniform(-0.35, 0.35)
        self.T_W_Ph = make_T(
            so3_exp(np.array([0.0, 0.0, yaw])), np.array([*rng.uniform(-0.03, 0.03, 2), 0.0])
        )
        top = float(phantom.size[2])
        target = self.T_W_Ph[:3, 3] + np.array([0.0, 0.0, 0.6 * top])
        dist = rng.uniform(0.55, 0.75)
        tilt = np.deg2rad(rng.uniform(20, 40))
        az = rng.uniform(0, 2 * np.pi)
        offset = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        eye = target + dist * offset
        up = -np.array([np.cos(az), np.sin(az), 0.0])  # the far side of the table at the top of the image
        self.T_W_C = look_at(eye, target, up)
        self.T_C_W = invert(self.T_W_C)
        self.T_C_Ph = self.T_C_W @ self.T_W_Ph
        self.table = make_box((1.4, 1.0, 0.03), (0.0, 0.0, -0.015)).with_color((150, 118, 84))
        self.background = render_scene(
            [(self.table, self.T_C_W, None), (phantom.mesh(), self.T_C_Ph, None)],
            self.K,
            self.width,
            self.height,
            background=(40, 40, 45),
        )
        # A static wood-like texture on the table pixels (low-pass noise stretched along one axis).
        tex = ndimage.gaussian_filter(rng.standard_normal((self.height, self.width)), (1.0, 6.0))
        tex /= max(float(tex.std()), 1e-9)
        table_px = self.background.object_id == TABLE
        col = self.background.color.astype(np.float32)
        col[table_px] *= (1.0 + 0.06 * tex[table_px])[:, None]
        self.background.color = np.clip(col, 0, 255).astype(np.uint8)

    def occluder_pose(self, T_C_P: np.ndarray, slide: float) -> np.ndarray:
        """T_C_O of the occluder between the camera and the probe; ``slide`` 1 = fully covering, 0 = out."""
        c = (
            T_C_P[:3, :3] @ np.array([0.0, 0.0, 0.5 * float(self.probe_mesh.vertices[:, 2].min())])
            + T_C_P[:3, 3]
        )
        d = float(np.linalg.norm(c))
        z = -c / d
        a = np.array([0.0, 1.0, 0.0])
        x = np.cross(a, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        pos = c * (1.0 - 0.14 / d) + (1.0 - slide) * 0.45 * x
        return make_T(np.stack([x, y, z], axis=1), pos)

    def render(self, T_C_P: np.ndarray, flex: np.ndarray, occluder_slide: float = 0.0) -> FrameRender:
        """Render the frame with the probe at T_C_P, the grip ``flex`` (5, 3) and the occluder's slide."""
        hand = self.hand.mesh(flex)
        items: list[tuple[Mesh, np.ndarray, None]] = [(self.probe_mesh, T_C_P, None), (hand, T_C_P, None)]
        if occluder_slide > 0:
            items.append((self.occluder, self.occluder_pose(T_C_P, occluder_slide), None))
        over = render_scene(items, self.K, self.width, self.height)
        alone = render_scene([(self.probe_mesh, T_C_P, None)], self.K, self.width, self.height)
        res = composite(self.background, over, object_offset=PROBE)
        mask = res.object_id == PROBE
        full = int(alone.mask.sum())
        # The static scene can hide the probe too (the phantom's far side): count it against the unoccluded
        # probe over the background.
        vis = float(mask.sum()) / full if full else 0.0
        return FrameRender(res, mask, vis, full)
