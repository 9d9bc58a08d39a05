"""OpenCL hole filling (``mlrecon/kernels/holefill.cl``): STICK (exactly the numpy reference) and the
gradient-aware fill (within float rounding of :func:`mlrecon.compound.holefill.gradient_aware_fill`).

Only the *band* of holes that a method can reach is processed: a STICK needs known voxels on both sides
within ``limit - 1`` steps, so only holes within Chebyshev distance ``limit - 2`` of known data can be filled;
the gradient-aware fill reaches ``max_distance`` layers. The band comes from one separable maximum filter of
the known mask (:func:`band`); after a freehand sweep most of the bounding box is far from data, and the
kernels run one work-item per listed voxel instead of one per grid voxel. Results are unchanged: voxels
outside the band are the ones no method could fill.
"""

from __future__ import annotations

import functools
from importlib import resources
from typing import Any

import numpy as np
from scipy import ndimage

from mlrecon.compound.opencl_backend import _context
from mlrecon.errors import UserError

_TYPES = {np.dtype(np.uint8): "uchar", np.dtype(np.uint16): "ushort", np.dtype(np.float32): "float"}


@functools.lru_cache(maxsize=4)
def _kernels(val_t: str) -> dict[str, Any]:
    import pyopencl as cl

    ctx, _ = _context()
    src = resources.files("mlrecon.kernels").joinpath("holefill.cl").read_text()
    prg = cl.Program(ctx, src).build(options=[f"-DVAL_T={val_t}"])
    names = ("stick", "to_float", "box_x", "box_pass", "gradient", "gradient_layer", "gather")
    return {n: cl.Kernel(prg, n) for n in names}


def _check(volume: np.ndarray) -> str:
    if volume.dtype not in _TYPES:
        raise UserError(f"OpenCL hole filling handles uint8, uint16 or float32 volumes, not {volume.dtype}")
    if volume.size >= 2**32:
        raise UserError(f"OpenCL hole filling handles volumes of fewer than 2^32 voxels, not {volume.size}")
    return _TYPES[volume.dtype]


def band(known: np.ndarray, radius: int, *, holes_only: bool = True) -> np.ndarray:
    """Flat indices of the voxels within Chebyshev distance ``radius`` of a known voxel.

    Parameters
    ----------
    known : ndarray
        (Z, Y, X) bool.
    radius : int
        Distance in voxels (0: the known voxels themselves).
    holes_only : bool
        Leave the known voxels out.

    Returns
    -------
    ndarray
        (K,) uint32 ascending flat indices.
    """
    k8 = np.ascontiguousarray(known, bool).view(np.uint8)
    if radius <= 0:
        sel = k8 if not holes_only else np.zeros_like(k8)
    else:
        sel = ndimage.maximum_filter(k8, size=2 * int(radius) + 1, mode="constant", cval=0)
        if holes_only:
            np.subtract(sel, k8, out=sel)  # the dilation contains the known voxels: 1 - 1 = 0 there
    return np.flatnonzero(sel).astype(np.uint32)


LOCAL = 64  # work-group size: fixed, so pocl compiles each kernel once, not once per list length


def _pad(idx: np.ndarray) -> np.ndarray:
    """The list padded to a multiple of LOCAL by repeating its last index (duplicates write equal values)."""
    extra = -idx.size % LOCAL
    return np.concatenate([idx, np.full(extra, idx[-1], idx.dtype)]) if extra else idx


def stick_scores(length_limit: int) -> np.ndarray:
    """(3 (limit + 1),) float64 stick scores ``1 / (total * sqrt(|d|^2))`` at ``3 total + |d|^2 - 1``.

    The same double operations as :func:`mlrecon.compound.holefill.stick_fill`, so the kernel's scores
    (and the ties between sticks) are bit-identical; index ``total = 0`` is unused.
    """
    tab = np.zeros(3 * (length_limit + 1))
    for total in range(1, length_limit + 1):
        for n2 in (1, 2, 3):
            tab[3 * total + n2 - 1] = 1.0 / (float(total) * np.sqrt(float(n2)))
    return tab


def _buffer(ctx: Any, array: np.ndarray) -> Any:
    import pyopencl as cl

    mf = cl.mem_flags
    return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(array))


def stick_fill_sparse(
    volume: np.ndarray, known: np.ndarray, length_limit: int, n_sticks: int
) -> tuple[np.ndarray, np.ndarray]:
    """STICK on the device over the holes within reach.

    Returns
    -------
    (index, values)
        (F,) uint32 flat indices of the holes a stick filled and their (F,) values (volume dtype).
    """
    import pyopencl as cl

    k = _kernels(_check(volume))
    ctx, q = _context()
    vol = np.ascontiguousarray(volume)
    kn = np.ascontiguousarray(known, bool)
    idx = band(kn, max(0, int(length_limit) - 2))
    if idx.size == 0 or length_limit < 3:
        return np.zeros(0, np.uint32), np.zeros(0, vol.dtype)
    pad = _pad(idx)
    vb, kb, ib = _buffer(ctx, vol), _buffer(ctx, kn.view(np.uint8)), _buffer(ctx, pad)
    sb = _buffer(ctx, stick_scores(int(length_limit)))
    ob = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, size=pad.size * vol.itemsize)
    fb = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, size=pad.size)
    nz, ny, nx = vol.shape
    integer = np.issubdtype(vol.dtype, np.integer)
    lo, hi = (float(np.iinfo(vol.dtype).min), float(np.iinfo(vol.dtype).max)) if integer else (-3e38, 3e38)
    k["stick"](
        q,
        (pad.size,),
        (LOCAL,),
        vb,
        kb,
        ib,
        sb,
        ob,
        fb,
        np.int32(nx),
        np.int32(ny),
        np.int32(nz),
        np.int32(length_limit),
        np.int32(n_sticks),
        np.int32(integer),
        np.float64(lo),
        np.float64(hi),
    )
    vals = np.empty(pad.size, vol.dtype)
    filled = np.empty(pad.size, np.uint8)
    cl.enqueue_copy(q, vals, ob)
    cl.enqueue_copy(q, filled, fb)
    vals, ok = vals[: idx.size], filled[: idx.size].astype(bool)
    return idx[ok], vals[ok]


def gradient_aware_fill_sparse(
    volume: np.ndarray,
    known: np.ndarray,
    *,
    max_distance: int = 9,
    edge_scale: float = 16.0,
    anisotropy: float = 16.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Gradient-aware fill on the device over the holes within ``max_distance`` layers of known data.

    Returns
    -------
    (index, values)
        (F,) uint32 flat indices of the filled holes and their (F,) values (volume dtype, rounded half up
        for integer volumes).
    """
    import pyopencl as cl

    k = _kernels(_check(volume))
    ctx, q = _context()
    mf = cl.mem_flags
    nz, ny, nx = volume.shape
    n = volume.size
    kn = np.ascontiguousarray(known, bool)
    if not kn.any() or kn.all():
        return np.zeros(0, np.uint32), np.zeros(0, volume.dtype)
    k8 = kn.view(np.uint8)
    v0 = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n)
    v1 = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n)
    vb = _buffer(ctx, volume)
    k["to_float"](q, (n,), None, vb, v0, v1)
    h0 = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=k8)
    h1 = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=k8)
    mean = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n)
    has = cl.Buffer(ctx, mf.READ_WRITE, size=n)
    s2 = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n)
    c2 = cl.Buffer(ctx, mf.READ_WRITE, size=n)
    dims = (np.int32(nx), np.int32(ny), np.int32(nz))
    g3 = (nx, ny, nz)
    # 3x3x3 box mean of the known data: separable passes x, y, z (mean / has end in the first pair); the
    # device runs them while the host lists the band.
    k["box_x"](q, g3, None, v0, h0, mean, has, *dims)
    k["box_pass"](q, g3, None, mean, has, s2, c2, *dims, np.int32(1), np.int32(0))
    k["box_pass"](q, g3, None, s2, c2, mean, has, *dims, np.int32(2), np.int32(1))
    q.flush()
    idx = band(kn, int(max_distance))
    if idx.size == 0:
        return np.zeros(0, np.uint32), np.zeros(0, volume.dtype)
    pad = _pad(idx)
    ib = _buffer(ctx, pad)
    loc = (LOCAL,)
    grad = cl.Buffer(ctx, mf.READ_WRITE, size=16 * pad.size)
    k["gradient"](q, (pad.size,), loc, mean, has, ib, grad, *dims, np.float32(edge_scale))
    changed = cl.Buffer(ctx, mf.READ_WRITE, size=4)
    flag = np.zeros(1, np.uint32)
    for _ in range(int(max_distance)):
        cl.enqueue_fill_buffer(q, changed, np.zeros(1, np.uint32), 0, 4)
        k["gradient_layer"](
            q, (pad.size,), loc, v0, h0, v1, h1, ib, grad, *dims, np.float32(anisotropy), changed
        )
        v0, v1, h0, h1 = v1, v0, h1, h0
        cl.enqueue_copy(q, flag, changed)
        if not flag[0]:
            break
    vc = cl.Buffer(ctx, mf.WRITE_ONLY, size=4 * pad.size)
    hc = cl.Buffer(ctx, mf.WRITE_ONLY, size=pad.size)
    k["gather"](q, (pad.size,), loc, v0, h0, ib, vc, hc)
    out = np.empty(pad.size, np.float32)
    have = np.empty(pad.size, np.uint8)
    cl.enqueue_copy(q, out, vc)
    cl.enqueue_copy(q, have, hc)
    out, have = out[: idx.size], have[: idx.size]
    ok = have > 0
    res = out[ok]
    if np.issubdtype(volume.dtype, np.integer):
        info = np.iinfo(volume.dtype)
        return idx[ok], np.clip(np.floor(res + 0.5), info.min, info.max).astype(volume.dtype)
    return idx[ok], res.astype(volume.dtype)


def _dense(volume: np.ndarray, index: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    out = np.array(volume, copy=True)
    newly = np.zeros(volume.shape, bool)
    out.reshape(-1)[index] = values
    newly.reshape(-1)[index] = True
    return out, newly


def stick_fill_opencl(
    volume: np.ndarray, known: np.ndarray, length_limit: int, n_sticks: int
) -> tuple[np.ndarray, np.ndarray]:
    """STICK on the device: ((Z, Y, X) filled volume, (Z, Y, X) bool newly filled)."""
    return _dense(volume, *stick_fill_sparse(volume, known, length_limit, n_sticks))


def gradient_aware_fill_opencl(
    volume: np.ndarray,
    known: np.ndarray,
    *,
    max_distance: int = 9,
    edge_scale: float = 16.0,
    anisotropy: float = 16.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Gradient-aware fill on the device: ((Z, Y, X) filled volume, (Z, Y, X) bool newly filled)."""
    index, values = gradient_aware_fill_sparse(
        volume, known, max_distance=max_distance, edge_scale=edge_scale, anisotropy=anisotropy
    )
    return _dense(volume, index, values)
