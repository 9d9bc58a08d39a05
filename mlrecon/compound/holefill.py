"""Hole filling: PLUS's methods (STICK, GAUSSIAN, GAUSSIAN_ACCUMULATION, NEAREST_NEIGHBOR,
DISTANCE_WEIGHT_INVERSE) and the paper's gradient-aware fill (GRADIENT_AWARE), vectorised numpy.

PLUS semantics (``vtkPlusFillHolesInVolume``), kept here:

* A voxel is *known* where the accumulation buffer is non-zero; only unknown voxels are filled, and every
  method reads the unfilled volume (fills never feed other fills).
* The elements are tried in order for each hole; the first that succeeds sets the voxel; if none succeeds the
  voxel stays 0.
* Results are cast to the volume type by truncation (C cast), not rounding; STICK also truncates each stick's
  interpolated value before averaging the best sticks.
* Windowed methods count known voxels inside the volume only but divide by the full ``size^3`` for the
  ``MinimumKnownVoxelsRatio`` test (strictly greater).

GRADIENT_AWARE (Wen et al. 2013 in spirit): holes are filled in fast-marching order of their (Chebyshev)
distance to known data, one layer at a time; a hole takes the weighted mean of its known or already filled
26-neighbours with weights ``exp(-k s (g . d)^2 / |d|^2) / |d|^2``, where ``g`` is the unit gradient of the
local mean of the known data and ``s`` the edge strength, so neighbours across an edge count little and
edges are not smeared. Holes farther than ``size`` layers from data stay 0.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from mlrecon.compound.plus_config import HoleFillingElement

STICKS = np.array(
    [
        [1, 0, 0],
        [0, 1, 0],
        [0, 0, 1],
        [1, 1, 0],
        [1, 0, 1],
        [0, 1, 1],
        [1, -1, 0],
        [1, 0, -1],
        [0, 1, -1],
        [1, 1, 1],
        [-1, 1, 1],
        [1, -1, 1],
        [-1, -1, 1],
    ],
    int,
)  # (x, y, z) stick directions, PLUS's list and order


def _cast(x: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.trunc(x), info.min, info.max).astype(dtype)
    return x.astype(dtype)


def fill_holes(
    volume: np.ndarray, accumulation: np.ndarray, elements: list[HoleFillingElement], backend: str = "numpy"
) -> np.ndarray:
    """Fill the unknown voxels of ``volume`` with ``elements`` tried in order.

    Parameters
    ----------
    volume : ndarray
        (Z, Y, X) reconstructed values.
    accumulation : ndarray
        (Z, Y, X) accumulation buffer / coverage; zero marks a hole.
    elements : list of HoleFillingElement
    backend : {"numpy", "opencl"}
        OpenCL runs STICK and GRADIENT_AWARE on the device (same results: exact / float rounding).

    Returns
    -------
    ndarray
        (Z, Y, X) filled volume, same dtype.
    """
    known = np.asarray(accumulation) != 0
    out = volume.copy()
    todo = ~known
    for el in elements:
        if not np.any(todo):
            break
        full: np.ndarray | None = None
        if backend == "opencl" and el.type in ("STICK", "GRADIENT_AWARE"):
            from mlrecon.compound import holefill_opencl as hc

            # Sparse results: flat indices and values of the holes filled (only the band within reach).
            if el.type == "STICK":
                index, values = hc.stick_fill_sparse(
                    volume, known, el.stick_length_limit, el.number_of_sticks
                )
            else:
                index, values = hc.gradient_aware_fill_sparse(volume, known, max_distance=el.size)
            take = todo.reshape(-1)[index]
            out.reshape(-1)[index[take]] = values[take]
            todo.reshape(-1)[index[take]] = False
            continue
        if el.type == "GRADIENT_AWARE":
            full, newly = gradient_aware_fill(volume, known, max_distance=el.size)
        if full is not None:
            sel = newly & todo
            out[sel] = full[sel]
            todo &= ~sel
            continue
        holes = np.nonzero(todo)
        if el.type == "STICK":
            vals, ok = stick_fill(volume, known, holes, el.stick_length_limit, el.number_of_sticks)
        elif el.type in ("GAUSSIAN", "GAUSSIAN_ACCUMULATION", "DISTANCE_WEIGHT_INVERSE"):
            vals, ok = kernel_fill(volume, known, accumulation, holes, el)
        elif el.type == "NEAREST_NEIGHBOR":
            vals, ok = nearest_fill(volume, known, holes, el.size, el.min_ratio)
        else:
            raise ValueError(f"unknown hole filling element type {el.type!r}")
        hz, hy, hx = (h[ok] for h in holes)
        out[hz, hy, hx] = vals[ok]
        todo[hz, hy, hx] = False
    return out


def _gather(
    volume: np.ndarray, known: np.ndarray, z: np.ndarray, y: np.ndarray, x: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inside, known, value) at integer coordinates, with out-of-volume treated as unknown."""
    nz, ny, nx = volume.shape
    inside = (z >= 0) & (z < nz) & (y >= 0) & (y < ny) & (x >= 0) & (x < nx)
    zc, yc, xc = np.clip(z, 0, nz - 1), np.clip(y, 0, ny - 1), np.clip(x, 0, nx - 1)
    return inside, known[zc, yc, xc] & inside, volume[zc, yc, xc]


def stick_fill(
    volume: np.ndarray, known: np.ndarray, holes: tuple[np.ndarray, ...], length_limit: int, n_sticks: int
) -> tuple[np.ndarray, np.ndarray]:
    """PLUS's STICK filling of the hole voxels ``holes`` (z, y, x index arrays).

    For each of 13 directions: the nearest known voxel forward within ``length_limit - 1`` steps, then
    backward
    within ``length_limit - 1 - forward`` steps; the stick's value interpolates the two ends linearly, its
    score
    is 1 / (length * |direction|). The best ``n_sticks`` score levels (ties all used) are averaged by score.

    Returns
    -------
    (values, ok)
        (K,) filled values (volume dtype) and (K,) bool success.
    """
    hz, hy, hx = holes
    k = hz.size
    vals = np.zeros((len(STICKS), k))
    scores = np.zeros((len(STICKS), k))
    integer = np.issubdtype(volume.dtype, np.integer)
    for s, (dx, dy, dz) in enumerate(STICKS):
        fwd = np.zeros(k, np.int64)
        fval = np.zeros(k)
        alive = np.ones(k, bool)
        for j in range(1, length_limit):
            inside, kn, v = _gather(volume, known, hz + j * dz, hy + j * dy, hx + j * dx)
            alive &= inside
            hit = alive & (fwd == 0) & kn
            fwd[hit] = j
            fval[hit] = v[hit]
        rvs = np.zeros(k, np.int64)
        rval = np.zeros(k)
        alive = fwd > 0
        for j in range(1, length_limit):
            inside, kn, v = _gather(volume, known, hz - j * dz, hy - j * dy, hx - j * dx)
            alive &= inside & (j + fwd + 1 <= length_limit)
            hit = alive & (rvs == 0) & kn
            rvs[hit] = j
            rval[hit] = v[hit]
        good = (fwd > 0) & (rvs > 0)
        total = (fwd + rvs + 1).astype(np.float64)
        w_fwd = (rvs + 1) / total
        w_rvs = 1.0 - w_fwd
        value = w_rvs * rval + w_fwd * fval
        vals[s] = np.trunc(value) if integer else value
        scores[s] = np.where(good, 1.0 / (total * np.sqrt(float(dx * dx + dy * dy + dz * dz))), 0.0)
    sum_wv = np.zeros(k)
    sum_w = np.zeros(k)
    used = np.zeros(k, np.int64)
    remaining = scores.copy()
    for _ in range(len(STICKS)):
        active = used < n_sticks
        best = remaining.max(axis=0)
        active &= best > 0
        if not np.any(active):
            break
        tie = (remaining == best[None, :]) & active[None, :]
        for st in range(len(STICKS)):  # stick by stick, the kernel's summation order
            sum_wv += np.where(tie[st], vals[st] * remaining[st], 0.0)
            sum_w += np.where(tie[st], remaining[st], 0.0)
        used += tie.sum(axis=0)
        remaining[tie] = 0.0
    ok = sum_w > 0
    res = np.zeros(k)
    res[ok] = sum_wv[ok] / sum_w[ok]
    return _cast(res, volume.dtype), ok


def _kernel(el: HoleFillingElement) -> np.ndarray:
    n = int(el.size)
    r = (n - 1) / 2.0
    g = np.arange(n) - r
    zz, yy, xx = np.meshgrid(g, g, g, indexing="ij")
    d2 = xx**2 + yy**2 + zz**2
    if el.type in ("GAUSSIAN", "GAUSSIAN_ACCUMULATION"):
        return np.exp(-d2 / (2.0 * el.stdev**2)).astype(np.float32).astype(np.float64)
    with np.errstate(divide="ignore"):
        k = np.where(d2 > 0, 1.0 / np.sqrt(d2), 0.0)
    return k.astype(np.float32).astype(np.float64)


def kernel_fill(
    volume: np.ndarray,
    known: np.ndarray,
    accumulation: np.ndarray,
    holes: tuple[np.ndarray, ...],
    el: HoleFillingElement,
) -> tuple[np.ndarray, np.ndarray]:
    """GAUSSIAN, GAUSSIAN_ACCUMULATION and DISTANCE_WEIGHT_INVERSE: a normalised convolution of known data."""
    kern = _kernel(el)
    weight = known.astype(np.float64)
    if el.type == "GAUSSIAN_ACCUMULATION":
        weight = weight * np.asarray(accumulation, np.float64)
    num = ndimage.correlate(weight * volume.astype(np.float64), kern, mode="constant", cval=0.0)
    den = ndimage.correlate(weight, kern, mode="constant", cval=0.0)
    count = ndimage.correlate(known.astype(np.float64), np.ones_like(kern), mode="constant", cval=0.0)
    n, d, c = num[holes], den[holes], np.rint(count[holes])
    ok = (d > 1e-300) & (c / float(kern.size) > el.min_ratio)
    res = np.zeros_like(n)
    res[ok] = n[ok] / d[ok]
    return _cast(res, volume.dtype), ok


def nearest_fill(
    volume: np.ndarray, known: np.ndarray, holes: tuple[np.ndarray, ...], size: int, min_ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """NEAREST_NEIGHBOR: the mean of the known voxels in the smallest cube (radius 1..(size-1)/2) holding
    any."""
    k = holes[0].size
    res = np.zeros(k)
    found = np.zeros(k, bool)
    cnt_found = np.zeros(k)
    kf = known.astype(np.float64)
    vf = kf * volume.astype(np.float64)
    for r in range(1, (int(size) - 1) // 2 + 1):
        w = 2 * r + 1
        box = np.ones((w, w, w))
        cnt = np.rint(ndimage.correlate(kf, box, mode="constant", cval=0.0)[holes])
        tot = ndimage.correlate(vf, box, mode="constant", cval=0.0)[holes]
        new = (~found) & (cnt > 0)
        res[new] = tot[new] / cnt[new]
        cnt_found[new] = cnt[new]
        found |= new
    ok = found & (cnt_found / float(size) ** 3 > min_ratio)
    return _cast(res, volume.dtype), ok


_NEIGHBOURS = np.array(
    [
        (dz, dy, dx)
        for dz in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dx in (-1, 0, 1)
        if (dz, dy, dx) != (0, 0, 0)
    ],
    int,
)


def box_mean(values: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean of the known values in each voxel's 3x3x3 box, and where any exists ((Z, Y, X) each)."""
    box = np.ones((3, 3, 3))
    s = ndimage.correlate(np.where(known, values, 0).astype(np.float64), box, mode="constant", cval=0.0)
    c = np.rint(ndimage.correlate(known.astype(np.float64), box, mode="constant", cval=0.0))
    return np.where(c > 0, s / np.maximum(c, 1), 0.0), c > 0


def unit_gradient(mean: np.ndarray, has: np.ndarray, edge_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(3, Z, Y, X) unit gradient (x, y, z components) of ``mean`` by central differences where both sides
    exist, and (Z, Y, X) edge strength ``min(|g| / edge_scale, 1)``."""
    g = np.zeros((3, *mean.shape))
    for a, axis in enumerate((2, 1, 0)):  # x, y, z
        fwd = np.roll(mean, -1, axis=axis)
        bwd = np.roll(mean, 1, axis=axis)
        ok = np.roll(has, -1, axis=axis) & np.roll(has, 1, axis=axis)
        edge = [slice(None)] * 3
        edge[axis] = slice(0, 1)
        ok[tuple(edge)] = False
        edge[axis] = slice(-1, None)
        ok[tuple(edge)] = False
        g[a] = np.where(ok, 0.5 * (fwd - bwd), 0.0)
    norm = np.sqrt((g**2).sum(axis=0))
    unit = np.where(norm > 0, g / np.where(norm > 0, norm, 1.0), 0.0)
    return unit, np.minimum(norm / edge_scale, 1.0)


def gradient_aware_fill(
    volume: np.ndarray,
    known: np.ndarray,
    *,
    max_distance: int = 9,
    edge_scale: float = 16.0,
    anisotropy: float = 16.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Gradient-aware fast-marching fill (numpy reference of the ``gradient_layer`` OpenCL kernel).

    Layer by layer (up to ``max_distance`` layers, i.e. Chebyshev distance to data), every hole with a known
    or already filled 26-neighbour takes the weighted mean of those neighbours with weights
    ``exp(-anisotropy * s * (g . d)^2 / |d|^2) / |d|^2``: ``g`` the unit gradient of the 3x3x3 mean of the
    known data (central differences), ``s = min(|gradient| / edge_scale, 1)`` its edge strength (grey
    levels per voxel), ``d`` the neighbour offset. Across an edge (``d`` along ``g``) the weight drops, so
    edges are continued, not smeared.

    Returns
    -------
    (filled, newly)
        (Z, Y, X) volume (input dtype, rounded half up) and the (Z, Y, X) bool mask of voxels filled here.
    """
    vol = volume.astype(np.float64)
    mean, has = box_mean(vol, known)
    unit, strength = unit_gradient(mean, has, edge_scale)
    have = known.copy()
    filled = np.where(known, vol, 0.0)
    nz, ny, nx = volume.shape
    conn = np.ones((3, 3, 3), bool)
    for _ in range(int(max_distance)):
        front = ndimage.binary_dilation(have, structure=conn) & ~have
        if not front.any():
            break
        z, y, x = np.nonzero(front)
        gx, gy, gz, st = unit[0][z, y, x], unit[1][z, y, x], unit[2][z, y, x], strength[z, y, x]
        sum_w = np.zeros(z.size)
        sum_v = np.zeros(z.size)
        for dz, dy, dx in _NEIGHBOURS:
            zz, yy, xx = z + dz, y + dy, x + dx
            ok = (zz >= 0) & (zz < nz) & (yy >= 0) & (yy < ny) & (xx >= 0) & (xx < nx)
            zc, yc, xc = np.clip(zz, 0, nz - 1), np.clip(yy, 0, ny - 1), np.clip(xx, 0, nx - 1)
            ok &= have[zc, yc, xc]
            d2 = float(dz * dz + dy * dy + dx * dx)
            along = gz * dz + gy * dy + gx * dx
            w = np.where(ok, np.exp(-anisotropy * st * along * along / d2) / d2, 0.0)
            sum_w += w
            sum_v += w * filled[zc, yc, xc]
        good = sum_w > 0
        filled[z[good], y[good], x[good]] = sum_v[good] / sum_w[good]
        have[z[good], y[good], x[good]] = True
    newly = have & ~known
    out = np.where(newly, filled, vol)
    if np.issubdtype(volume.dtype, np.integer):
        info = np.iinfo(volume.dtype)
        return np.clip(np.floor(out + 0.5), info.min, info.max).astype(volume.dtype), newly
    return out.astype(volume.dtype), newly
