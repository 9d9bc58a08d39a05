"""FoundationPose render-and-compare with user-supplied refiner and scorer ONNX models, on the CPU rasterizer.

Conventions follow FoundationPose (Wen et al., CVPR 2024) and its released configuration
(``crop_ratio`` 1.2, ``input_resize`` 160 x 160, ``normalize_xyz`` true, ``rot_rep`` axis-angle,
``rot_normalizer`` 20 degrees):

* The mesh is used centred at its bounding-box centre (frame {O}); poses are T_C_O inside this module and
  converted back to T_C_P (``T_C_P = T_C_O @ T_O_P``) at the end.
* Crop: around the projected object centre, a square whose half side is the projected radius
  ``crop_ratio * diameter / 2``, warped to 160 x 160 (``K_crop = S K`` with ``S`` the crop's similarity).
* Inputs: per hypothesis, a rendered crop A (``input1`` / ``render_input``) and the observed crop B
  (``input2`` / ``transf_input``), each [N, 160, 160, 6] float32 NHWC: RGB / 255 then XYZ, the camera-frame
  points minus the hypothesis' object centre, divided by ``diameter / 2``; points with z < 1 mm or a
  normalised coordinate of magnitude >= 2 are zero.
* Refiner outputs (``output1`` / ``trans``, ``output2`` / ``rot``, [N, 3]) are an egocentric delta:
  ``t_B = t_A + trans * diameter / 2`` and ``R_B = dR R_A`` with ``dR = exp(tanh(rot) * rot_normalizer)^T``
  (FoundationPose's ``so3_exp_map(...).permute(0, 2, 1)``).
* Scorer outputs (``output1`` / ``scores``, [N] or [N, 1]): the best hypothesis has the highest score.
* Registration: 42 views (icosphere) x 6 in-plane rotations, translation from the mask (box centre at the
  median masked depth), 5 refine passes, then scoring; tracking: 2 refine passes from the last pose.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.geometry.transforms import make_T, so3_exp
from mlrecon.render.mesh import Mesh
from mlrecon.render.rasterizer import render
from mlrecon.runtime.stage import StageConfigError

CROP = 160
ROT_NORMALIZER = 0.3490658503988659
SCHEMES = {
    # refiner input names (rendered, observed) -> (trans output, rot output); scorer output
    "ngc": {"inputs": ("input1", "input2"), "refine_out": ("output1", "output2"), "score_out": "output1"},
    "hwc": {
        "inputs": ("render_input", "transf_input"),
        "refine_out": ("trans", "rot"),
        "score_out": "scores",
    },
}


def icosphere_vertices(subdivisions: int = 1) -> np.ndarray:
    """Unit vertices of an icosphere: 12 (0 subdivisions), 42 (1), 162 (2) ..."""
    t = (1.0 + 5**0.5) / 2.0
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
         [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    verts = [np.array(x, float) / np.linalg.norm(x) for x in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int, cache: dict[tuple[int, int], int] = cache) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new
    return np.asarray(verts)


def rotation_hypotheses(n_views_subdiv: int = 1, n_inplane: int = 6) -> np.ndarray:
    """(V * n_inplane, 3, 3) rotations R_C_O: the camera looks at the object from each icosphere direction,
    rolled about its optical axis by ``k * 360 / n_inplane`` degrees."""
    out = []
    for d in icosphere_vertices(n_views_subdiv):
        z = -d  # camera optical axis in the object frame points from the camera to the object
        up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R_O_C = np.stack([x, y, z], axis=1)
        for k in range(n_inplane):
            roll = so3_exp(np.array([0.0, 0.0, 2 * np.pi * k / n_inplane]))
            out.append(roll @ R_O_C.T)
    return np.asarray(out)


def guess_translation(mask: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Object centre (3,) from the mask's box centre at the median masked depth (FoundationPose's guess)."""
    vs, us = np.nonzero(mask)
    if len(us) == 0:
        return None
    valid = (np.asarray(mask) != 0) & (depth >= 0.001)
    if not np.any(valid):
        return None
    uc, vc = (us.min() + us.max()) / 2.0, (vs.min() + vs.max()) / 2.0
    zc = float(np.median(depth[valid]))
    return np.linalg.inv(K) @ np.array([uc, vc, 1.0]) * zc


def crop_transform(
    T_C_O: np.ndarray, K: np.ndarray, diameter: float, crop_ratio: float = 1.2, size: int = CROP
) -> np.ndarray:
    """(3, 3) similarity S from image pixels to crop pixels (``K_crop = S K``), FoundationPose's window."""
    t = T_C_O[:3, 3]
    r = crop_ratio * diameter / 2.0
    pts = t[None, :] + np.array([[0, 0, 0], [r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0]])
    uv = (pts @ K.T)[:, :2] / pts[:, 2:3]
    c = uv[0]
    r_px = float(np.max(np.abs(uv[1:] - c)))
    left, top = c[0] - r_px, c[1] - r_px
    s = size / (2.0 * r_px)
    return np.array([[s, 0, -s * left], [0, s, -s * top], [0, 0, 1.0]])


def warp_crop(img: np.ndarray, S: np.ndarray, size: int = CROP, nearest: bool = False) -> np.ndarray:
    """Sample ``img`` (H, W[, C]) on the crop grid: crop pixel (i, j) <- image point S^-1 (j, i, 1).
    Bilinear (or nearest); outside the image gives 0."""
    H, W = img.shape[:2]
    Si = np.linalg.inv(S)
    jj, ii = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64))
    u = Si[0, 0] * jj + Si[0, 2]
    v = Si[1, 1] * ii + Si[1, 2]
    a = img.astype(np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if nearest:
        ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        ok = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        out = a[np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)]
        out[~ok] = 0
    else:
        u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        wu, wv = (u - u0)[..., None], (v - v0)[..., None]
        ok = (u0 >= 0) & (u0 + 1 < W) & (v0 >= 0) & (v0 + 1 < H)
        u0c, v0c = np.clip(u0, 0, W - 2), np.clip(v0, 0, H - 2)
        out = (
            a[v0c, u0c] * (1 - wu) * (1 - wv)
            + a[v0c, u0c + 1] * wu * (1 - wv)
            + a[v0c + 1, u0c] * (1 - wu) * wv
            + a[v0c + 1, u0c + 1] * wu * wv
        )
        out[~ok] = 0
    return out[..., 0] if img.ndim == 2 else out


def depth_to_xyz(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth (m) -> (H, W, 3) camera-frame points using intrinsics K of that image."""
    H, W = depth.shape
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    z = depth.astype(np.float64)
    return np.stack([(jj - K[0, 2]) / K[0, 0] * z, (ii - K[1, 2]) / K[1, 1] * z, z], axis=-1)


def normalize_xyz(xyz: np.ndarray, center: np.ndarray, diameter: float) -> np.ndarray:
    """FoundationPose's XYZ input: (xyz - center) / (diameter / 2), zero where z < 1 mm or |value| >= 2."""
    out = (xyz - center[None, None, :]) / (diameter / 2.0)
    invalid = (xyz[..., 2:3] < 0.001) | (np.abs(out) >= 2)
    return np.where(invalid, 0.0, out).astype(np.float32)


def make_input(rgb_crop: np.ndarray, xyz_crop: np.ndarray, center: np.ndarray, diameter: float) -> np.ndarray:
    """(160, 160, 6) float32: RGB / 255 and normalised XYZ."""
    return np.concatenate(
        [rgb_crop.astype(np.float32) / 255.0, normalize_xyz(xyz_crop, center, diameter)], axis=-1
    ).astype(np.float32)


def apply_delta(
    T_A: np.ndarray,
    trans: np.ndarray,
    rot: np.ndarray,
    diameter: float,
    rot_normalizer: float = ROT_NORMALIZER,
) -> np.ndarray:
    """Egocentric update of poses T_A (N, 4, 4) by refiner outputs trans, rot (N, 3) (module docstring)."""
    T_A = np.asarray(T_A, float).reshape(-1, 4, 4)
    dR = np.swapaxes(so3_exp(np.tanh(np.asarray(rot, float).reshape(-1, 3)) * rot_normalizer), -1, -2)
    T_B = T_A.copy()
    T_B[:, :3, 3] = T_A[:, :3, 3] + np.asarray(trans, float).reshape(-1, 3) * (diameter / 2.0)
    T_B[:, :3, :3] = dR @ T_A[:, :3, :3]
    return T_B


def _session(path: Path, param: str) -> Any:
    import onnxruntime as ort

    if not path.is_file():
        raise StageConfigError(
            f"{param}: {path} does not exist (give the path of the FoundationPose ONNX file)"
        )
    try:
        return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as e:
        raise StageConfigError(f"{param}: {path} is not a loadable ONNX model ({e})") from None


def _scheme(sess: Any, param: str, path: Path) -> str:
    names = {i.name for i in sess.get_inputs()}
    for k, s in SCHEMES.items():
        if set(s["inputs"]) <= names:
            return k
    raise StageConfigError(
        f"{param}: {path} has inputs {sorted(names)}, expected input1/input2 (NGC refine_model/score_model) "
        "or render_input/transf_input (refiner_hwc/scorer_hwc)"
    )


@dataclasses.dataclass
class FPConfig:
    """Settings (FoundationPose's defaults)."""

    crop_ratio: float = 1.2
    rot_normalizer: float = ROT_NORMALIZER
    register_passes: int = 5
    track_passes: int = 2
    views_subdiv: int = 1
    n_inplane: int = 6
    batch: int = 64


class FoundationPose:
    """Registration and tracking with a refiner and a scorer ONNX model (either naming scheme).

    Parameters
    ----------
    mesh : Mesh
        The probe in {P}, metres.
    refiner, scorer : Path
        ONNX files.
    config : FPConfig, optional
    """

    def __init__(self, mesh: Mesh, refiner: Path, scorer: Path, config: FPConfig | None = None) -> None:
        self.cfg = config or FPConfig()
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        self.center = 0.5 * (lo + hi)
        self.mesh_O = Mesh(mesh.vertices - self.center, mesh.faces, mesh.face_colors)
        self.diameter = float(np.linalg.norm(hi - lo))
        self.T_O_P = make_T(np.eye(3), -self.center)
        self.T_P_O = make_T(np.eye(3), self.center)
        self.refiner = _session(refiner, "refiner")
        self.scorer = _session(scorer, "scorer")
        self.ref_scheme = _scheme(self.refiner, "refiner", refiner)
        self.score_scheme = _scheme(self.scorer, "scorer", scorer)

    def crops(
        self, T_C_O: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rendered (A) and observed (B) inputs [N, 160, 160, 6] of poses T_C_O (N, 4, 4)."""
        N = len(T_C_O)
        A = np.zeros((N, CROP, CROP, 6), np.float32)
        B = np.zeros((N, CROP, CROP, 6), np.float32)
        for i, T in enumerate(T_C_O):
            S = crop_transform(T, K, self.diameter, self.cfg.crop_ratio)
            Kc = S @ K
            r = render(self.mesh_O, T, Kc, CROP, CROP)
            A[i] = make_input(r.color, depth_to_xyz(r.depth, Kc), T[:3, 3], self.diameter)
            rgb_c = warp_crop(rgb, S)
            d_c = warp_crop(depth, S, nearest=True)
            B[i] = make_input(rgb_c, depth_to_xyz(d_c, Kc), T[:3, 3], self.diameter)
        return A, B

    def _run(
        self, sess: Any, scheme: str, A: np.ndarray, B: np.ndarray, outputs: list[str]
    ) -> list[np.ndarray]:
        a, b = SCHEMES[scheme]["inputs"]
        return [np.asarray(x) for x in sess.run(outputs, {a: A, b: B})]

    def refine(
        self, T_C_O: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, passes: int
    ) -> np.ndarray:
        """``passes`` refiner updates of poses T_C_O (N, 4, 4); returns (N, 4, 4)."""
        T = np.asarray(T_C_O, float).reshape(-1, 4, 4).copy()
        outs = list(SCHEMES[self.ref_scheme]["refine_out"])
        for _ in range(passes):
            for s in range(0, len(T), self.cfg.batch):
                A, B = self.crops(T[s : s + self.cfg.batch], rgb, depth, K)
                trans, rot = self._run(self.refiner, self.ref_scheme, A, B, outs)
                T[s : s + self.cfg.batch] = apply_delta(
                    T[s : s + self.cfg.batch], trans, rot, self.diameter, self.cfg.rot_normalizer
                )
        return T

    def score(self, T_C_O: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N,) scorer output of poses T_C_O (N, 4, 4)."""
        out = str(SCHEMES[self.score_scheme]["score_out"])
        scores = []
        for s in range(0, len(T_C_O), self.cfg.batch):
            A, B = self.crops(T_C_O[s : s + self.cfg.batch], rgb, depth, K)
            scores.append(self._run(self.scorer, self.score_scheme, A, B, [out])[0].reshape(-1))
        return np.concatenate(scores) if scores else np.zeros(0)

    def register(
        self, mask: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray
    ) -> np.ndarray | None:
        """Global registration: T_C_P (4, 4) from a mask and an RGB-D frame, or None without a mask."""
        t = guess_translation(np.asarray(mask) != 0, depth, K)
        if t is None:
            return None
        R = rotation_hypotheses(self.cfg.views_subdiv, self.cfg.n_inplane)
        T = make_T(R, np.broadcast_to(t, (len(R), 3)))
        T = self.refine(T, rgb, depth, K, self.cfg.register_passes)
        best = int(np.argmax(self.score(T, rgb, depth, K)))
        return T[best] @ self.T_O_P

    def track(self, T_C_P: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
        """One tracking step: ``track_passes`` refinements from the previous T_C_P; returns T_C_P."""
        T = self.refine((T_C_P @ self.T_P_O)[None], rgb, depth, K, self.cfg.track_passes)
        return T[0] @ self.T_O_P
