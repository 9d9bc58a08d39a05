"""Sparse view models of a rigid object (after Stoiber et al., ICG / SRT3D).

For ``n_views`` viewpoints spread evenly on a sphere around the model (a Fibonacci lattice), the mesh is
rendered with the CPU rasterizer and two sparse point sets are sampled from each rendering:

* surface points: visible surface points with their outward normals (for the depth term);
* contour points: points on the silhouette with the silhouette's outward normal lifted to 3D (for the
  region term); a silhouette pixel's centre lies about half a pixel inside the silhouette, so each point
  is moved out by half a pixel at its depth.

Everything is stored in the model frame, so that at run time a tracker picks the view closest to the
current viewing direction and transforms its points with the pose. The result is cached on disk in
``cache_dir`` under a key made of the mesh's sha256 and the build parameters.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
from scipy import ndimage

from mlrecon.geometry.transforms import invert, look_at
from mlrecon.render.mesh import Mesh
from mlrecon.render.rasterizer import render

VERSION = 3


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly on the sphere (golden-angle spiral)."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def view_pose(direction: np.ndarray, center: np.ndarray, distance: float) -> np.ndarray:
    """T_C_M of a virtual camera at ``center + distance * direction`` (model frame) looking at ``center``."""
    d = np.asarray(direction, float)
    up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    T_M_C = look_at(center + distance * d, center, up)
    return invert(T_M_C)


@dataclasses.dataclass
class ViewModel:
    """Sparse per-view point sets of one mesh, model frame, metres.

    Attributes
    ----------
    directions : ndarray
        (V, 3) unit vectors from the model centre towards each virtual camera.
    surface_points, surface_normals : ndarray
        (V, Ns, 3) visible surface points and outward unit normals.
    contour_points, contour_normals : ndarray
        (V, Nc, 3) silhouette points and the silhouette's outward unit normal (orthogonal to the view ray).
    center : ndarray
        (3,) bounding-box centre of the mesh.
    bbox_dims : ndarray
        (3,) bounding-box extents.
    visible_centroids : ndarray
        (V, 3) mean of each view's visible surface (all rendered pixels, not just the samples).
    key : str
        Cache key (mesh hash + parameters).
    """

    directions: np.ndarray
    surface_points: np.ndarray
    surface_normals: np.ndarray
    contour_points: np.ndarray
    contour_normals: np.ndarray
    center: np.ndarray
    bbox_dims: np.ndarray
    visible_centroids: np.ndarray
    key: str = ""

    @property
    def n_views(self) -> int:
        return int(self.directions.shape[0])

    def closest_view(self, T_C_M: np.ndarray) -> int:
        """Index of the view whose direction is closest to the camera's direction seen from the model."""
        R, t = T_C_M[:3, :3], T_C_M[:3, 3]
        cam_in_model = -R.T @ t - self.center
        d = cam_in_model / max(float(np.linalg.norm(cam_in_model)), 1e-12)
        return int(np.argmax(self.directions @ d))

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        tmp.replace(path)

    @staticmethod
    def load(path: Path) -> ViewModel:
        with np.load(path, allow_pickle=False) as z:
            kw = {f.name: z[f.name] for f in dataclasses.fields(ViewModel)}
        kw["key"] = str(kw["key"])
        return ViewModel(**kw)


def _sample(idx: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` indices drawn from ``idx`` (without replacement where possible, then repeated)."""
    if len(idx) == 0:
        return idx
    if len(idx) >= n:
        return np.sort(rng.choice(idx, n, replace=False))
    return np.resize(idx, n)


def build_view_model(
    mesh: Mesh,
    n_views: int = 500,
    n_surface: int = 200,
    n_contour: int = 200,
    image_size: int = 240,
    distance: float = 0.5,
    seed: int = 0,
) -> ViewModel:
    """Render ``mesh`` from ``n_views`` directions and sample the sparse point sets.

    Parameters
    ----------
    mesh : Mesh
        The object, metres.
    n_views : int
        Number of viewpoints on the sphere.
    n_surface, n_contour : int
        Points per view for the depth and region terms.
    image_size : int
        Side of the square virtual image, pixels (the model fills about 80 % of it).
    distance : float
        Distance of the virtual camera from the model centre, metres.
    seed : int
        Seed of the point sampling.

    Returns
    -------
    ViewModel
    """
    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no triangles")
    vmin, vmax = mesh.vertices.min(0), mesh.vertices.max(0)
    center = 0.5 * (vmin + vmax)
    dims = vmax - vmin
    diag = float(np.linalg.norm(dims))
    f = 0.8 * image_size * distance / diag
    c = (image_size - 1) / 2.0
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    dirs = fibonacci_sphere(n_views)
    rng = np.random.default_rng(seed)
    SP = np.zeros((n_views, n_surface, 3))
    SN = np.zeros((n_views, n_surface, 3))
    CP = np.zeros((n_views, n_contour, 3))
    CN = np.zeros((n_views, n_contour, 3))
    VC = np.zeros((n_views, 3))
    vv, uu = np.mgrid[0:image_size, 0:image_size].astype(np.float64)
    for i, d in enumerate(dirs):
        T_C_M = view_pose(d, center, distance)
        R = T_C_M[:3, :3]
        r = render(mesh, T_C_M, K, image_size, image_size)
        m = r.mask
        z = r.depth.astype(np.float64)
        P = np.stack([(uu - c) / f * z, (vv - c) / f * z, z], axis=-1)  # camera frame
        # surface samples away from the silhouette and from depth discontinuities
        inner = ndimage.binary_erosion(m, iterations=2)
        gz = np.hypot(*np.gradient(np.where(m, z, 0.0)))
        flat = inner & (gz < 0.004)
        idx = np.flatnonzero(flat) if np.any(flat) else np.flatnonzero(m)
        s = _sample(idx, n_surface, rng)
        Pm = (P.reshape(-1, 3)[s] - T_C_M[:3, 3]) @ R
        Nc = r.normals.reshape(-1, 3)[s].astype(np.float64)
        SP[i], SN[i] = Pm, Nc @ R
        VC[i] = ((P[m] - T_C_M[:3, 3]) @ R).mean(0)
        # contour samples: mask pixels with a background 4-neighbour
        border = m & ~ndimage.binary_erosion(m)
        cidx = _sample(np.flatnonzero(border), n_contour, rng)
        sm = ndimage.gaussian_filter(m.astype(np.float64), 1.0)
        gy, gx = np.gradient(sm)
        n2 = -np.column_stack([gx.ravel()[cidx], gy.ravel()[cidx]])
        n2 /= np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-12)
        pc = P.reshape(-1, 3)[cidx]
        # lift the image-plane normal to 3D: orthogonal to the viewing ray through the point
        n3 = np.column_stack([n2, np.zeros(len(cidx))])
        ray = pc / np.linalg.norm(pc, axis=1, keepdims=True)
        n3 = n3 - np.sum(n3 * ray, axis=1, keepdims=True) * ray
        n3 /= np.maximum(np.linalg.norm(n3, axis=1, keepdims=True), 1e-12)
        # a silhouette pixel's centre lies half a pixel inside the true silhouette: move it out
        pc = pc + n3 * (0.5 * pc[:, 2:3] / f)
        CP[i] = (pc - T_C_M[:3, 3]) @ R
        CN[i] = n3 @ R
    return ViewModel(dirs, SP, SN, CP, CN, center, dims, VC)


def view_model_key(mesh: Mesh, **params: float | int) -> str:
    """Cache key: sha256 of the mesh and the build parameters."""
    h = hashlib.sha256()
    h.update(mesh.sha256().encode())
    h.update(json.dumps({"version": VERSION, **params}, sort_keys=True).encode())
    return h.hexdigest()[:32]


def cached_view_model(mesh: Mesh, cache_dir: Path, **params: int | float) -> ViewModel:
    """:func:`build_view_model` with an on-disk cache ``cache_dir/view_models/<key>.npz``."""
    key = view_model_key(mesh, **params)
    path = Path(cache_dir) / "view_models" / f"{key}.npz"
    if path.is_file():
        try:
            vm = ViewModel.load(path)
            if vm.key == key:
                return vm
        except (OSError, ValueError, KeyError):
            pass
    vm = build_view_model(mesh, **params)  # type: ignore[arg-type]
    vm.key = key
    try:
        vm.save(path)
    except OSError:
        pass
    return vm
