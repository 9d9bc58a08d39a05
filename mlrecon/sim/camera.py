"""An Astra-2-like structured-light RGB-D camera: intrinsics, depth noise and colour noise.

Depth noise (axial), after Nguyen, Izadi & Lovell, "Modeling Kinect Sensor Noise for Improved 3D
Reconstruction and Tracking" (3DIMPVT 2012), fitted on a Kinect v1, the structured-light design the Astra
family follows::

    sigma_z(z, theta) = a + b (z - z0)^2 + c / sqrt(z) * theta^2 / (pi/2 - theta)^2      [m]
    a = 1.2e-3 m, b = 1.9e-3 m^-1, z0 = 0.4 m, c = 1.0e-4 m^1.5

with theta the angle between the surface normal and the viewing ray. So the error grows with the square of
distance (Khoshelham & Elberink 2012 report the same law) and sharply at grazing angles. At 0.6 m head-on
sigma_z = 1.28 mm, in line with the Astra's specified +-1-3 mm at 1 m. The depth is then quantised to 1 mm
(the sensor's uint16 millimetre output) and has holes:

* at depth discontinuities: the projector-camera baseline (75 mm) shadows the far side of every step;
  a pixel is a hole when a surface nearer by more than ``edge_jump`` lies within the shadow width
  ``f * baseline * (1/z_near - 1/z_far)`` pixels on the projector side;
* at grazing angles: dropped with probability rising from 0 at ``theta_hole_start`` (70 deg) to 1 at 85 deg;
* a little temporal flicker: a per-frame random 0.3 % dropout, extra dropout along depth edges (the edge
  pixels that come and go), and a per-frame global offset of 0.2 mm RMS;
* outside the working range [0.3 m, 8 m].

Colour: the render's flat shading times a per-frame exposure gain (1 +- 3 %, slow drift), plus per-pixel
Gaussian luminance read noise (0.8 DN) and shot noise (0.12 sqrt(DN); 1.6 DN in all at mid-grey: what is
left after the camera's own denoising, and what keeps a 640x480 recording compressible), rounded to uint8.
Depth and colour are registered (one K), as the Astra's depth-to-colour registration delivers.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

# Astra 2: 640 x 480 depth, field of view 58.4 x 45.5 deg (square pixels, f about 572 px at 640 x 480).
ASTRA2_HFOV_DEG = 58.4
ASTRA2_VFOV_DEG = 45.5


def astra2_intrinsics(width: int = 640, height: int = 480) -> np.ndarray:
    """(3, 3) pinhole K of an Astra-2-like camera at ``width`` x ``height`` pixels (same field of view)."""
    fx = 0.5 * width / np.tan(np.deg2rad(ASTRA2_HFOV_DEG) / 2)
    fy = 0.5 * height / np.tan(np.deg2rad(ASTRA2_VFOV_DEG) / 2)
    f = 0.5 * (fx + fy)  # square pixels
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=8)
def unit_rays(height: int, width: int, fx: float, cx: float, cy: float, fy: float) -> np.ndarray:
    """(H, W, 3) float32 unit viewing rays of every pixel in {C} (cached, read-only)."""
    v, u = np.mgrid[0:height, 0:width]
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones((height, width))], axis=-1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    out = ray.astype(np.float32)
    out.setflags(write=False)
    return out


def incidence_angles(
    normals: np.ndarray, K: np.ndarray, u0: int = 0, v0: int = 0, full: tuple[int, int] | None = None
) -> np.ndarray:
    """(h, w) float32 angle (rad) between each pixel's normal (h, w, 3) and its viewing ray.

    For a crop, ``u0, v0`` is its corner in the image of intrinsics K and ``full`` = (W, H) that image's
    size (the rays are then sliced from the full image's cached rays).
    """
    h, w = normals.shape[:2]
    W, H = full if full is not None else (w + u0, h + v0)
    ray = unit_rays(H, W, float(K[0, 0]), float(K[0, 2]), float(K[1, 2]), float(K[1, 1]))[
        v0 : v0 + h, u0 : u0 + w
    ]
    cos_t = np.abs(np.einsum("ijk,ijk->ij", normals, ray))
    return np.arccos(np.clip(cos_t, 0.0, 1.0)).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class DepthNoiseModel:
    """Parameters of the structured-light depth model (see the module docstring); metres and radians."""

    a: float = 1.2e-3
    b: float = 1.9e-3
    z0: float = 0.4
    c: float = 1.0e-4
    quantum: float = 1e-3
    baseline: float = 0.075
    edge_jump: float = 0.01
    theta_hole_start_deg: float = 70.0
    theta_hole_full_deg: float = 85.0
    dropout: float = 0.003
    edge_flicker: float = 0.3
    frame_offset_rms: float = 0.0002
    z_min: float = 0.3
    z_max: float = 8.0
    scale: float = 1.0

    def sigma(self, z: np.ndarray, theta: np.ndarray | float = 0.0) -> np.ndarray:
        """Axial depth noise std (metres) at depth z (m) and incidence angle theta (rad)."""
        z = np.asarray(z, float)
        th = np.clip(np.asarray(theta, float), 0.0, np.deg2rad(89.0))
        s = self.a + self.b * (z - self.z0) ** 2
        s = s + self.c / np.sqrt(np.maximum(z, 1e-3)) * th**2 / (np.pi / 2 - th) ** 2
        return self.scale * s

    def apply(
        self,
        depth: np.ndarray,
        normals: np.ndarray,
        K: np.ndarray,
        rng: np.random.Generator,
        theta: np.ndarray | None = None,
        sigma: np.ndarray | None = None,
    ) -> np.ndarray:
        """Turn a clean render into a sensor frame.

        Parameters
        ----------
        depth : ndarray
            (H, W) float clean depth z, metres; 0 = nothing.
        normals : ndarray
            (H, W, 3) unit camera-frame normals (facing the camera); used for the incidence angle when
            ``theta`` is not given.
        K : ndarray
            (3, 3) intrinsics, pixels (rays for the incidence angle, focal length for the shadow width).
        rng : numpy.random.Generator
        theta : ndarray, optional
            (H, W) precomputed :func:`incidence_angles` (the simulator caches the static scene's).
        sigma : ndarray, optional
            (H, W) precomputed :meth:`sigma` of (depth, theta) (likewise cached for the static scene).

        Returns
        -------
        ndarray
            (H, W) float32 noisy, quantised depth, metres; 0 = no measurement.
        """
        z = np.asarray(depth, np.float32)
        H, W = z.shape
        valid = z > 0
        # Incidence angle: between the normal and the ray towards the camera.
        f_px = float(K[0, 0])
        if theta is None:
            theta = incidence_angles(normals, K)
        if sigma is None:
            sigma = self.sigma(z, theta)
        noisy = rng.standard_normal((H, W), dtype=np.float32)
        noisy *= sigma
        noisy += z
        noisy += np.float32(rng.normal(0.0, self.frame_offset_rms))
        holes = ~valid | (z < self.z_min) | (z > self.z_max)
        # Grazing angles (random draws only where the probability is positive).
        t0, t1 = np.deg2rad(self.theta_hole_start_deg), np.deg2rad(self.theta_hole_full_deg)
        gi = np.flatnonzero(theta > t0)
        if len(gi):
            p_graze = np.clip((theta.ravel()[gi] - t0) / (t1 - t0), 0.0, 1.0)
            holes.ravel()[gi[rng.random(len(gi)) < p_graze]] = True
        # Projector shadow: the projector sits `baseline` to the camera's +x, so a near surface at column e
        # shadows the far surface to its right over f*b*(1/z_near - 1/z_far) pixels. Vectorised over the
        # edges: every edge pixel spawns candidates up to the widest possible shadow.
        zf = np.where(valid, z, 1e6)  # "nothing" is far away (1/z about 0)
        jump_r = zf[:, :-1] < zf[:, 1:] - self.edge_jump  # near at e, far at e + 1
        er, ec = np.nonzero(jump_r)
        edge = np.zeros((H, W), bool)
        edge[er, ec + 1] = True
        jump_l = zf[:, 1:] < zf[:, :-1] - self.edge_jump
        lr, lc = np.nonzero(jump_l)
        edge[lr, lc] = True
        if len(er):
            zn = zf[er, ec]
            zfar = np.max(np.where(valid, z, 0.0))
            wmax = np.ceil(f_px * self.baseline * (1.0 / zn - 1.0 / max(zfar, 1e-6))).astype(np.int64)
            wmax = np.clip(wmax, 1, W)
            rep = np.repeat(np.arange(len(er)), wmax)
            k = np.arange(rep.size) - np.repeat(np.cumsum(wmax) - wmax, wmax) + 1
            cc = ec[rep] + k
            ok = cc < W
            rep, cc, k = rep[ok], cc[ok], k[ok]
            rr = er[rep]
            zx = zf[rr, cc]
            zr = zn[rep]
            width = f_px * self.baseline * (1.0 / zr - 1.0 / zx)
            shadow = (zx > zr + self.edge_jump) & (width >= k)
            holes[rr[shadow], cc[shadow]] = True
        # Vertical steps lose a pixel too (no projector shadow, but the edge pixel is unreliable).
        vj = np.abs(np.diff(zf, axis=0)) > self.edge_jump
        edge[1:] |= vj
        edge[:-1] |= vj
        ei = np.flatnonzero(edge)
        holes.ravel()[ei[rng.random(len(ei)) < self.edge_flicker]] = True
        # Random dropout: a binomial count of pixels at uniformly drawn places.
        n_drop = int(rng.binomial(H * W, self.dropout))
        holes.ravel()[rng.integers(0, H * W, n_drop)] = True
        q = np.round(noisy / np.float32(self.quantum)) * np.float32(self.quantum)
        q[holes | (q <= 0)] = 0.0
        return q.astype(np.float32, copy=False)


@dataclasses.dataclass(frozen=True)
class ColorNoiseModel:
    """Exposure and sensor noise of the colour camera (DN = 8-bit digital numbers)."""

    read_dn: float = 0.8
    shot: float = 0.12
    gain_rms: float = 0.03

    def apply(self, color: np.ndarray, gain: float, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 clean colour, exposure ``gain`` -> (H, W, 3) uint8 noisy colour.

        The noise is luminance noise, shared by the three channels (a camera's ISP suppresses chroma noise
        much more than luma noise); its std follows the pixel's mean level. The gain is a 256-entry table.
        """
        level = (color.sum(axis=2, dtype=np.uint16) // 3).astype(np.uint8)
        lut = np.sqrt(self.read_dn**2 + self.shot**2 * np.arange(256) * gain).astype(np.float32)
        noise = rng.standard_normal(level.shape, dtype=np.float32)
        noise *= lut[level]
        out = (np.arange(256) * gain).astype(np.float32)[color]
        out += noise[..., None]
        np.clip(out, 0, 255, out=out)
        return np.rint(out, out=out).astype(np.uint8)


def exposure_gains(n: int, rng: np.random.Generator, rms: float = 0.03, hz: float = 30.0) -> np.ndarray:
    """(n,) slowly drifting exposure gains around 1 (auto-exposure hunting), one per frame."""
    t = np.arange(n) / hz
    f = rng.uniform(0.05, 0.5, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    a = rng.normal(0, rms / np.sqrt(1.5), 3)
    return 1.0 + np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None]), axis=0)
