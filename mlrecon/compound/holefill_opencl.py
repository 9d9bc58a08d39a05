"""OpenCL hole filling (``mlrecon/kernels/holefill.cl``): STICK (exactly the numpy reference) and the
gradient-aware fill (within float rounding of :func:`mlrecon.compound.holefill.gradient_aware_fill`)."""

from __future__ import annotations

import functools
from importlib import resources
from typing import Any

import numpy as np

from mlrecon.compound.opencl_backend import _context
from mlrecon.errors import UserError

_TYPES = {np.dtype(np.uint8): "uchar", np.dtype(np.uint16): "ushort", np.dtype(np.float32): "float"}


@functools.lru_cache(maxsize=4)
def _kernels(val_t: str) -> dict[str, Any]:
    import pyopencl as cl

    ctx, _ = _context()
    src = resources.files("mlrecon.kernels").joinpath("holefill.cl").read_text()
    prg = cl.Program(ctx, src).build(options=[f"-DVAL_T={val_t}"])
    return {n: cl.Kernel(prg, n) for n in ("stick", "box_mean", "gradient", "gradient_layer")}


def _check(volume: np.ndarray) -> str:
    if volume.dtype not in _TYPES:
        raise UserError(f"OpenCL hole filling handles uint8, uint16 or float32 volumes, not {volume.dtype}")
    return _TYPES[volume.dtype]


def stick_fill_opencl(
    volume: np.ndarray, known: np.ndarray, length_limit: int, n_sticks: int
) -> tuple[np.ndarray, np.ndarray]:
    """STICK over the whole volume: ((Z, Y, X) filled volume, (Z, Y, X) bool newly filled)."""
    import pyopencl as cl

    k = _kernels(_check(volume))
    ctx, q = _context()
    mf = cl.mem_flags
    vol = np.ascontiguousarray(volume)
    vb = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=vol)
    kb = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(known, np.uint8))
    ob = cl.Buffer(ctx, mf.WRITE_ONLY, size=vol.nbytes)
    fb = cl.Buffer(ctx, mf.WRITE_ONLY, size=vol.size)
    nz, ny, nx = vol.shape
    integer = np.issubdtype(vol.dtype, np.integer)
    lo, hi = (float(np.iinfo(vol.dtype).min), float(np.iinfo(vol.dtype).max)) if integer else (-3e38, 3e38)
    k["stick"](
        q,
        (nx, ny, nz),
        None,
        vb,
        kb,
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
    out = np.empty_like(vol)
    filled = np.empty(vol.shape, np.uint8)
    cl.enqueue_copy(q, out, ob)
    cl.enqueue_copy(q, filled, fb)
    return out, filled.astype(bool)


def gradient_aware_fill_opencl(
    volume: np.ndarray,
    known: np.ndarray,
    *,
    max_distance: int = 9,
    edge_scale: float = 16.0,
    anisotropy: float = 16.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Gradient-aware fill on the device: ((Z, Y, X) filled volume, (Z, Y, X) bool newly filled)."""
    import pyopencl as cl

    _check(volume)
    k = _kernels("float")
    ctx, q = _context()
    mf = cl.mem_flags
    nz, ny, nx = volume.shape
    n = volume.size
    val = np.ascontiguousarray(volume, np.float32)
    kn = np.ascontiguousarray(known, np.uint8)
    v0 = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=val)
    h0 = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=kn)
    v1 = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n)
    h1 = cl.Buffer(ctx, mf.READ_WRITE, size=n)
    mean = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n)
    has = cl.Buffer(ctx, mf.READ_WRITE, size=n)
    grad = cl.Buffer(ctx, mf.READ_WRITE, size=16 * n)
    dims = (np.int32(nx), np.int32(ny), np.int32(nz))
    g3 = (nx, ny, nz)
    k["box_mean"](q, g3, None, v0, h0, mean, has, *dims)
    k["gradient"](q, g3, None, mean, has, grad, *dims, np.float32(edge_scale))
    changed = cl.Buffer(ctx, mf.READ_WRITE, size=4)
    flag = np.zeros(1, np.uint32)
    for _ in range(int(max_distance)):
        cl.enqueue_fill_buffer(q, changed, np.zeros(1, np.uint32), 0, 4)
        k["gradient_layer"](q, g3, None, v0, h0, v1, h1, grad, *dims, np.float32(anisotropy), changed)
        v0, v1, h0, h1 = v1, v0, h1, h0
        cl.enqueue_copy(q, flag, changed)
        if not flag[0]:
            break
    out = np.empty(volume.shape, np.float32)
    have = np.empty(volume.shape, np.uint8)
    cl.enqueue_copy(q, out, v0)
    cl.enqueue_copy(q, have, h0)
    newly = (have > 0) & ~known.astype(bool)
    res = np.where(newly, out, volume.astype(np.float32))
    if np.issubdtype(volume.dtype, np.integer):
        info = np.iinfo(volume.dtype)
        return np.clip(np.floor(res + 0.5), info.min, info.max).astype(volume.dtype), newly
    return res.astype(volume.dtype), newly
