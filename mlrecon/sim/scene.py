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
from mlrecon.render.rasterizer import RenderResult, composite, rasterize_triangles, render_scene
from mlrecon.sim.camera import incidence_angles
from mlrecon.sim.hand import HandModel, occluder_mesh
from mlrecon.sim.phantom import Phantom

TABLE, PHANTOM, PROBE, HAND, OCCLUDER = 0, 1, 2, 3, 4


@dataclasses.dataclass
class FrameRender:
    """One camera frame before sensor noise.

    Attributes
    ----------
    color : ndarray
        (H, W, 3) uint8 shaded colour of the whole scene.
    depth : ndarray
        (H, W) float32 clean depth, metres, 0 where nothing.
    object_id : ndarray
        (H, W) int16 visible object (``TABLE``, ``PHANTOM``, ``PROBE``, ``HAND``, ``OCCLUDER``), -1 none.
    theta : ndarray
        (H, W) float32 incidence angle of every pixel, radians (for the depth noise).
    probe_mask : ndarray
        (H, W) bool, the visible probe pixels.
    visible_fraction : float
        Visible probe pixels over the probe's pixels when nothing occludes it (0 if it is out of view).
    probe_pixels : int
        Pixels the probe would cover unoccluded.
    box : tuple or None
        (u0, v0, u1, v1) pixel box where the moving objects were drawn (outside it the frame is the static
        render), None when they are off-screen.
    """

    color: np.ndarray
    depth: np.ndarray
    object_id: np.ndarray
    theta: np.ndarray
    probe_mask: np.ndarray
    visible_fraction: float
    probe_pixels: int
    box: tuple[int, int, int, int] | None = None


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
        self.theta_bg = incidence_angles(self.background.normals, self.K)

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

    def _crop(self, items: list[tuple[Mesh, np.ndarray, None]]) -> tuple[int, int, int, int] | None:
        """Pixel box (u0, v0, u1, v1), exclusive ends, holding every item's projection; None if off-screen."""
        pts = []
        for mesh, T, _ in items:
            v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
            v = v[v[:, 2] > 1e-3]
            if len(v):
                pts.append(v)
        if not pts:
            return None
        p = np.concatenate(pts) @ self.K.T
        uv = p[:, :2] / p[:, 2:3]
        u0 = int(np.clip(np.floor(uv[:, 0].min()) - 1, 0, self.width))
        v0 = int(np.clip(np.floor(uv[:, 1].min()) - 1, 0, self.height))
        u1 = int(np.clip(np.ceil(uv[:, 0].max()) + 2, 0, self.width))
        v1 = int(np.clip(np.ceil(uv[:, 1].max()) + 2, 0, self.height))
        if u1 <= u0 or v1 <= v0:
            return None
        return u0, v0, u1, v1

    def render(self, T_C_P: np.ndarray, flex: np.ndarray, occluder_slide: float = 0.0) -> FrameRender:
        """Render the frame with the probe at T_C_P, the grip ``flex`` (5, 3) and the occluder's slide.

        Only the moving objects are rasterised, inside the pixel box of their projection, and z-merged over
        the static render.
        """
        hand = self.hand.mesh(flex)
        items: list[tuple[Mesh, np.ndarray, None]] = [(self.probe_mesh, T_C_P, None), (hand, T_C_P, None)]
        if occluder_slide > 0:
            items.append((self.occluder, self.occluder_pose(T_C_P, occluder_slide), None))
        bg = self.background
        color, depth, obj = bg.color.copy(), bg.depth.copy(), bg.object_id.copy()
        box = self._crop(items)
        theta = self.theta_bg.copy()
        full = 0
        if box is not None:
            u0, v0, u1, v1 = box
            Kc = self.K.copy()
            Kc[0, 2] -= u0
            Kc[1, 2] -= v0
            w, h = u1 - u0, v1 - v0
            over = render_scene(items, Kc, w, h)
            v = self.probe_mesh.vertices @ T_C_P[:3, :3].T + T_C_P[:3, 3]
            _, alone = rasterize_triangles(v[self.probe_mesh.faces], Kc, w, h)
            full = int((alone >= 0).sum())
            sl = (slice(v0, v1), slice(u0, u1))
            base = RenderResult(
                bg.color[sl], bg.depth[sl], bg.mask[sl], bg.face_id[sl], bg.object_id[sl], bg.normals[sl]
            )
            merged = composite(base, over, object_offset=PROBE)
            color[sl] = merged.color
            depth[sl] = merged.depth
            obj[sl] = merged.object_id
            theta[sl] = incidence_angles(merged.normals, self.K, u0, v0, (self.width, self.height))
        mask = obj == PROBE
        # The static scene can hide the probe too: visibility counts against the probe alone.
        vis = float(mask.sum()) / full if full else 0.0
        return FrameRender(color, depth, obj, theta, mask, vis, full, box)
