"""The surface that moves with the tracked object: the hand holding the probe, learned from depth.

A sonographer's hand covers much of the probe, often the part whose shape fixes the probe's turn about its
long axis. The hand itself is not round, and over seconds it holds the probe rigidly. So while the probe is
tracked well, the measured depth points near the probe (but not on it) are carried into the model frame and
accumulated in a voxel grid there. What moves with the probe (the hand) keeps landing in the same voxels and
builds up weight; what does not (the phantom, the table, an occluding sheet) slides through the grid and
fades; a voxel that the camera sees through (a measurement well behind it) is cleared. The voxels with
enough weight are extra depth-term points for the tracker (:mod:`mlrecon.track.icg`), with the mean of the
measured normals.

Everything is in the model frame {M} (the probe frame {P}: z out of the transducer face, handle towards -z),
metres. Points in front of ``face_clearance_m`` above the face (the skin around the probe) are never
learned.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from mlrecon.track.projection import depth_under, project

DISTANCE_GRID_M = 0.0015


@dataclasses.dataclass
class AttachedConfig:
    """Settings of :class:`AttachedSurface` (metres, seconds).

    ``voxel_m`` grid size; points between ``surface_clearance_m`` and ``margin_m`` from the model's surface
    and at ``z < -face_clearance_m`` are learned; the weight of a voxel halves every ``half_life_s`` of
    learning (no decay while the tracker does not learn, so the hand is remembered through an occlusion)
    and a voxel is attached once its weight reaches ``min_weight`` (about that many frames in a row); a
    voxel seen through by more than ``free_space_m`` loses ``free_space_factor`` of its weight; ``stride``
    is the pixel step of the depth sampled; at most ``max_points`` are handed to the tracker. The measured
    normals come from the depth smoothed over ``normal_box_px`` pixels (a box mean, only where the box has
    no hole and no step of more than ``edge_fraction`` of the depth), differenced ``normal_step_px``
    pixels either side; a voxel's point and normal are the mean of all its pixels in a frame.
    """

    voxel_m: float = 0.003
    margin_m: float = 0.03
    surface_clearance_m: float = 0.005
    face_clearance_m: float = 0.02
    half_life_s: float = 0.5
    min_weight: float = 8.0
    free_space_m: float = 0.006
    free_space_factor: float = 0.5
    stride: int = 3
    max_points: int = 300
    normal_box_px: int = 3
    normal_step_px: int = 2
    edge_fraction: float = 0.02


class AttachedSurface:
    """Voxel model, in the object's frame, of the surface that moves rigidly with it.

    Parameters
    ----------
    model_points : ndarray
        (N, 3) points on the object's own surface, model frame, metres (to tell the object from what is
        attached to it).
    config : AttachedConfig, optional
    """

    def __init__(self, model_points: np.ndarray, config: AttachedConfig | None = None) -> None:
        self.cfg = config or AttachedConfig()
        pts = np.asarray(model_points, float).reshape(-1, 3)
        self.lo = pts.min(axis=0) - self.cfg.margin_m
        self.hi = pts.max(axis=0) + self.cfg.margin_m
        # distance to the object's surface on a fine grid, looked up per point (a k-d tree query per frame
        # costs more than the tracker itself)
        h = DISTANCE_GRID_M
        dshape = np.ceil((self.hi - self.lo) / h).astype(int) + 1
        occ = np.ones(tuple(dshape), bool)
        ijk = np.clip(np.floor((pts - self.lo) / h).astype(int), 0, dshape - 1)
        occ[tuple(ijk.T)] = False
        self.distance = ndimage.distance_transform_edt(occ, sampling=h).astype(np.float32)
        self.shape = np.ceil((self.hi - self.lo) / self.cfg.voxel_m).astype(int) + 1
        n = int(np.prod(self.shape))
        self.weight = np.zeros(n)
        self.sum_p = np.zeros((n, 3))
        self.sum_n = np.zeros((n, 3))

    def clear(self) -> None:
        """Forget everything learnt (a new track starts)."""
        self.weight[:] = 0.0
        self.sum_p[:] = 0.0
        self.sum_n[:] = 0.0

    def _voxel(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ijk = np.floor((p - self.lo) / self.cfg.voxel_m).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        flat = np.ravel_multi_index(tuple(ijk[ok].T), tuple(self.shape)) if np.any(ok) else np.zeros(0, int)
        return flat, ok

    def update(
        self,
        T_C_M: np.ndarray,
        depth: np.ndarray,
        K: np.ndarray,
        dt: float,
        votes: float = 1.0,
        stride: int | None = None,
    ) -> None:
        """Learn from one frame whose pose ``T_C_M`` (4, 4) is trusted.

        Parameters
        ----------
        T_C_M : ndarray
            (4, 4) object pose in the camera frame.
        depth : ndarray
            (H, W) metres, 0 = no data.
        K : ndarray
            (3, 3) intrinsics.
        dt : float
            Seconds since the previous update (for the decay).
        votes : float
            Weight each voxel hit in this frame gets (1 per frame; ``min_weight`` makes one frame's
            surface attached at once).
        stride : int, optional
            Pixel step of the depth sampled (default ``cfg.stride``).
        """
        c = self.cfg
        f = 0.5 ** (max(dt, 0.0) / c.half_life_s)
        self.weight *= f
        self.sum_p *= f
        self.sum_n *= f
        self._carve(T_C_M, depth, K)
        pc, nc = self._measured_points(T_C_M, depth, K, c.stride if stride is None else stride)
        if len(pc) == 0:
            return
        R, t = T_C_M[:3, :3], T_C_M[:3, 3]
        pm = (pc - t) @ R
        nm = nc @ R
        keep = np.all((pm >= self.lo) & (pm < self.hi), axis=1) & (pm[:, 2] < -c.face_clearance_m)
        pm, nm = pm[keep], nm[keep]
        ijk = np.floor((pm - self.lo) / DISTANCE_GRID_M).astype(int)
        ijk = np.minimum(ijk, np.array(self.distance.shape) - 1)
        d = self.distance[tuple(ijk.T)]
        keep = (d > c.surface_clearance_m) & (d <= c.margin_m)
        pm, nm = pm[keep], nm[keep]
        flat, ok = self._voxel(pm)
        if len(flat) == 0:
            return
        # one vote per voxel and frame, whatever the number of pixels in it, shared by its pixels: the mean
        # of a voxel's pixels, not one of them (one pixel's depth noise is about 1.3 mm, half the voxel)
        v, inv, count = np.unique(flat, return_inverse=True, return_counts=True)
        share = votes / count[inv]
        self.weight[v] += votes
        np.add.at(self.sum_p, flat, share[:, None] * pm[ok])
        np.add.at(self.sum_n, flat, share[:, None] * nm[ok])

    def _measured_points(
        self, T_C_M: np.ndarray, depth: np.ndarray, K: np.ndarray, stride: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) and unit normals (N, 3, facing the camera) of the depth pixels in the
        image box of the model's bounds, every ``stride`` pixels.

        The normal of a pixel is the cross product of the central differences, ``normal_step_px`` either
        side, of the depth box-smoothed over ``normal_box_px`` pixels. Differences of the raw depth one
        pixel either side (about 1 mm apart at 0.6 m, with 1.3 mm of noise and 1 mm quantisation) gave
        normals tens of degrees off, which the tracker's point-to-plane term then took as the hand's shape:
        with the head of the probe hidden the turn about its axis rests on these normals."""
        c = self.cfg
        H, W = depth.shape
        corners = np.array(np.meshgrid(*zip(self.lo, self.hi, strict=True))).reshape(3, -1).T
        cc = corners @ T_C_M[:3, :3].T + T_C_M[:3, 3]
        empty = np.zeros((0, 3)), np.zeros((0, 3))
        if np.any(cc[:, 2] <= 1e-3):
            return empty
        u, v = project(K, cc).T
        s = max(int(stride), 1)
        box, step = max(int(c.normal_box_px), 1), max(int(c.normal_step_px), 1)
        m = step + box  # margin of the window around the box, pixels
        u0, u1 = max(int(u.min()), m), min(int(np.ceil(u.max())), W - 1 - m)
        v0, v1 = max(int(v.min()), m), min(int(np.ceil(v.max())), H - 1 - m)
        if u1 <= u0 or v1 <= v0:
            return empty
        win = np.asarray(depth[v0 - m : v1 + m, u0 - m : u1 + m], np.float64)
        smooth = _box_smoothed(win, box, c.edge_fraction)
        vv, uu = np.mgrid[v0:v1:s, u0:u1:s]
        a, b = vv - (v0 - m), uu - (u0 - m)
        z, zc = win[a, b], smooth[a, b]
        zr, zl, zd, zu = smooth[a, b + step], smooth[a, b - step], smooth[a + step, b], smooth[a - step, b]
        ok = (z > 0) & (zc > 0) & (zr > 0) & (zl > 0) & (zd > 0) & (zu > 0)
        # a depth edge is not a surface
        ok &= (np.abs(zr - zl) < c.edge_fraction * zc) & (np.abs(zd - zu) < c.edge_fraction * zc)
        if not np.any(ok):
            return empty
        uu, vv = uu[ok].astype(float), vv[ok].astype(float)
        z, zr, zl, zd, zu = z[ok], zr[ok], zl[ok], zd[ok], zu[ok]

        def back(u_: np.ndarray, v_: np.ndarray, z_: np.ndarray) -> np.ndarray:
            return np.column_stack([(u_ - K[0, 2]) / K[0, 0] * z_, (v_ - K[1, 2]) / K[1, 1] * z_, z_])

        p = back(uu, vv, z)
        du = back(uu + step, vv, zr) - back(uu - step, vv, zl)
        dv = back(uu, vv + step, zd) - back(uu, vv - step, zu)
        n = np.cross(du, dv)
        n /= np.maximum(np.linalg.norm(n, axis=1), 1e-12)[:, None]
        n[np.sum(n * p, axis=1) > 0] *= -1.0
        return p, n

    def _carve(self, T_C_M: np.ndarray, depth: np.ndarray, K: np.ndarray) -> None:
        """Weaken the voxels the camera sees through (a measurement well behind them)."""
        idx = np.flatnonzero(self.weight > 1.0)
        if len(idx) == 0:
            return
        pm = self.sum_p[idx] / self.weight[idx, None]
        pc = pm @ T_C_M[:3, :3].T + T_C_M[:3, 3]
        _, _, zm, inside = depth_under(pc, depth, K)
        through = inside & (zm > 0) & (zm > pc[:, 2] + self.cfg.free_space_m)
        f = self.cfg.free_space_factor
        self.weight[idx[through]] *= f
        self.sum_p[idx[through]] *= f
        self.sum_n[idx[through]] *= f

    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The attached surface: points (N, 3), unit normals (N, 3), model frame, and weights (N,) in
        (0, 1] (1 at twice ``min_weight``); at most ``max_points``, the heaviest first."""
        c = self.cfg
        idx = np.flatnonzero(self.weight >= c.min_weight)
        if len(idx) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        if len(idx) > c.max_points:
            idx = idx[np.argsort(-self.weight[idx])[: c.max_points]]
        p = self.sum_p[idx] / self.weight[idx, None]
        n = self.sum_n[idx] / self.weight[idx, None]
        nn = np.linalg.norm(n, axis=1)
        good = nn > 0.5  # normals that agree from frame to frame
        n = n[good] / nn[good, None]
        w = np.minimum(self.weight[idx[good]] / (2.0 * c.min_weight), 1.0)
        return p[good], n, w


def _box_smoothed(depth: np.ndarray, box: int, edge_fraction: float) -> np.ndarray:
    """Box mean of ``depth`` (H, W) metres over ``box`` x ``box`` pixels where the whole box has depth and
    its depths span less than ``edge_fraction`` of the mean; 0 elsewhere (a hole or a depth step)."""
    if box <= 1:
        return depth.copy()
    valid = depth > 0
    mean = ndimage.uniform_filter(depth, box, mode="constant")
    full = ndimage.uniform_filter(valid.astype(np.float64), box, mode="constant") > 1.0 - 1e-9
    hi = ndimage.maximum_filter(np.where(valid, depth, 0.0), box, mode="constant")
    lo = ndimage.minimum_filter(np.where(valid, depth, np.inf), box, mode="constant")
    ok = full & (hi - lo < edge_fraction * mean)
    return np.where(ok, mean, 0.0)
