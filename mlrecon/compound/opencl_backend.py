"""OpenCL backend of the reconstructor (pyopencl; pocl's CPU device where there is no GPU).

:class:`OpenCLAccumulator` keeps the accumulation buffers on the device and runs the kernels of
``mlrecon/kernels/compound.cl`` over batches of frames. Results match the numpy reference
(:mod:`mlrecon.compound.accumulate`) exactly for nearest-voxel compounding and within float rounding for the
trilinear mean (float32 atomic sums on the device, float64 in numpy).
"""

from __future__ import annotations

import functools
import os
from importlib import resources
from typing import Any

import numpy as np

from mlrecon.compound.grid import Grid
from mlrecon.errors import UserError

CHUNK = 64
_KERNELS = (
    "nn_mean",
    "nn_max",
    "nn_latest_stamp",
    "nn_latest_write",
    "lin_splat",
    "lin_latest_write",
    "rebase_stamps",
    "finish_nn_mean",
    "finish_lin_mean",
)
_KEY_LIMIT = 2**32 - 1


@functools.lru_cache(maxsize=1)
def _context() -> tuple[Any, Any]:
    try:
        import pyopencl as cl
    except ImportError as e:  # pragma: no cover - pyopencl is a dependency
        raise UserError(f"the OpenCL backend needs pyopencl ({e}); use --backend numpy") from None
    try:
        platforms = cl.get_platforms()
    except cl.Error as e:
        raise UserError(f"no OpenCL platform is available ({e}); use --backend numpy") from None
    devices = [d for p in platforms for d in p.get_devices()]
    if not devices:
        raise UserError("no OpenCL device is available; use --backend numpy")
    want = os.environ.get("MLRECON_OPENCL_DEVICE", "")
    gpus = [d for d in devices if d.type & cl.device_type.GPU]
    chosen = next((d for d in devices if want and want.lower() in d.name.lower()), None) or (
        gpus[0] if gpus else devices[0]
    )
    ctx = cl.Context([chosen])
    return ctx, cl.CommandQueue(ctx)


@functools.lru_cache(maxsize=4)
def _program(pixel_type: str) -> Any:
    import pyopencl as cl

    ctx, _ = _context()
    src = resources.files("mlrecon.kernels").joinpath("compound.cl").read_text()
    return cl.Program(ctx, src).build(options=[f"-DPIXEL_T={pixel_type}", f"-DCHUNK={CHUNK}"])


def segments(pixel_index: np.ndarray, width: int, chunk: int = CHUNK) -> np.ndarray:
    """Split ascending flat pixel indices into row runs of at most ``chunk`` consecutive pixels.

    Returns
    -------
    ndarray
        (S, 4) int32 rows ``(v, u0, length, k0)``: image row, first column, run length and the paste ordinal
        (position in ``pixel_index``) of the run's first pixel.
    """
    p = np.asarray(pixel_index, np.int64)
    if p.size == 0:
        return np.zeros((0, 4), np.int32)
    v, u = p // width, p % width
    new = np.ones(p.size, bool)
    new[1:] = (np.diff(p) != 1) | (v[1:] != v[:-1])
    run_id = np.cumsum(new) - 1
    run_start = np.flatnonzero(new)
    pos_in_run = np.arange(p.size) - run_start[run_id]
    first = new | (pos_in_run % chunk == 0)
    starts = np.flatnonzero(first)
    lengths = np.diff(np.r_[starts, p.size])
    return np.stack([v[starts], u[starts], lengths, starts], axis=1).astype(np.int32)


def device_name() -> str:
    """Name of the OpenCL device in use."""
    ctx, _ = _context()
    return str(ctx.devices[0].name)


class OpenCLAccumulator:
    """Device-side accumulation for one reconstruction (see
    :class:`~mlrecon.compound.reconstruct.Reconstructor`).

    Parameters
    ----------
    grid : Grid
    frame_shape : (H, W)
    pixel_index : ndarray
        (P,) flat indices of the pasted pixels (clip/fan mask), ascending.
    settings : reconstruct.Settings
    dtype : numpy dtype of the frames (uint8 or uint16)
    """

    def __init__(
        self,
        grid: Grid,
        frame_shape: tuple[int, int],
        pixel_index: np.ndarray,
        settings: Any,
        dtype: np.dtype,
    ) -> None:
        import pyopencl as cl

        if dtype not in (np.dtype(np.uint8), np.dtype(np.uint16)):
            raise UserError(
                f"the OpenCL backend compounds uint8 or uint16 frames, not {dtype}; use --backend numpy"
            )
        self.cl = cl
        self.ctx, self.queue = _context()
        prg = _program("uchar" if dtype == np.uint8 else "ushort")
        self.k = {name: cl.Kernel(prg, name) for name in _KERNELS}
        self.grid = grid
        self.dtype = dtype
        self.height, self.width = frame_shape
        self.mode = settings.compounding
        self.interp = settings.interpolation
        self.plus_fixed = np.int32(1 if settings.plus_arithmetic and settings.plus_fixed_point else 0)
        thr = settings.pixel_rejection_threshold
        self.reject = np.uint32(0 if thr is None else max(0, int(np.ceil(thr))))
        self.n_pix = int(pixel_index.size)
        segs = segments(pixel_index, self.width)
        self.n_chunks = int(segs.shape[0])
        mf = cl.mem_flags
        self.pix_buf = cl.Buffer(
            self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(segs)
        )
        n = grid.n_voxels
        self.count = self._zeros(n, np.uint32)
        self.value = self._zeros(n, np.uint32)  # sums (NN mean), maxima, or LATEST stamps
        self.latest = self._zeros(n, np.uint32) if self.mode == "latest" else None
        if self.interp == "linear" and self.mode == "mean":
            self.wsum = self._zeros(n, np.float32)
            self.vsum = self._zeros(n, np.float32)
        else:
            self.wsum = self.vsum = self._zeros(1, np.float32)
        self.key_base = 1
        self._frames_buf: Any = None
        self._frames_cap = 0

    def _zeros(self, n: int, dtype: Any) -> Any:
        buf = self.cl.Buffer(
            self.ctx, self.cl.mem_flags.READ_WRITE, size=max(1, n) * np.dtype(dtype).itemsize
        )
        self.cl.enqueue_fill_buffer(
            self.queue, buf, np.zeros(1, dtype), 0, max(1, n) * np.dtype(dtype).itemsize
        )
        return buf

    def _upload(self, frames: np.ndarray) -> Any:
        nbytes = frames.nbytes
        if self._frames_buf is None or nbytes > self._frames_cap:
            self._frames_buf = self.cl.Buffer(self.ctx, self.cl.mem_flags.READ_ONLY, size=nbytes)
            self._frames_cap = nbytes
        self.cl.enqueue_copy(self.queue, self._frames_buf, np.ascontiguousarray(frames), is_blocking=False)
        return self._frames_buf

    def add(self, frames: np.ndarray, fixed: np.ndarray) -> int:
        """Paste (N, H, W) frames with (N, 3, 3) fixed-point matrices; returns the batch size."""
        cl = self.cl
        n = frames.shape[0]
        keys_per_frame = self.n_pix * (8 if self.interp == "linear" else 1)
        if keys_per_frame * n >= _KEY_LIMIT // 2:
            half = max(1, n // 2)
            return self.add(frames[:half], fixed[:half]) + self.add(frames[half:], fixed[half:])
        if self.mode == "latest" and self.key_base + keys_per_frame * n >= _KEY_LIMIT:
            self.k["rebase_stamps"](self.queue, (self.grid.n_voxels,), None, self.value)
            self.key_base = 2
        fbuf = self._upload(frames)
        mats = cl.Buffer(
            self.ctx,
            cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
            hostbuf=np.ascontiguousarray(fixed.reshape(n, 9), np.int64),
        )
        nx, ny, nz = (np.int32(d) for d in self.grid.dims)
        common = (
            fbuf,
            self.pix_buf,
            np.int32(self.n_pix),
            np.int32(self.width),
            np.int32(self.height * self.width),
            mats,
            nx,
            ny,
            nz,
        )
        gsize = (self.n_chunks, n)
        base = np.uint32(self.key_base)
        if self.interp == "nearest":
            if self.mode == "mean":
                self.k["nn_mean"](self.queue, gsize, None, *common, self.value, self.count, self.reject)
            elif self.mode == "maximum":
                self.k["nn_max"](self.queue, gsize, None, *common, self.value, self.count, self.reject)
            else:
                self.k["nn_latest_stamp"](
                    self.queue, gsize, None, *common, self.value, self.count, self.reject, base
                )
                self.k["nn_latest_write"](
                    self.queue, gsize, None, *common, self.value, self.latest, self.reject, base
                )
        else:
            mode = {"mean": 0, "maximum": 1, "latest": 2}[self.mode]
            self.k["lin_splat"](
                self.queue,
                gsize,
                None,
                *common,
                self.wsum,
                self.vsum,
                self.value,
                self.count,
                self.reject,
                np.int32(mode),
                base,
                self.plus_fixed,
            )
            if self.mode == "latest":
                self.k["lin_latest_write"](
                    self.queue,
                    gsize,
                    None,
                    *common,
                    self.value,
                    self.latest,
                    self.reject,
                    base,
                    self.plus_fixed,
                )
        if self.mode == "latest":
            self.key_base += keys_per_frame * n
        return n

    def finish_queue(self) -> None:
        self.queue.finish()

    def _read(self, buf: Any, dtype: Any) -> np.ndarray:
        out = np.empty(self.grid.n_voxels, dtype)
        self.cl.enqueue_copy(self.queue, out, buf)
        return out

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(values, known, count): (V,) output-dtype values, (V,) bool known, (V,) uint32 hit counts."""
        n = self.grid.n_voxels
        count = self._read(self.count, np.uint32)
        if self.mode == "mean":
            out = self._zeros(n, np.uint32)
            if self.interp == "nearest":
                self.k["finish_nn_mean"](self.queue, (n,), None, self.value, self.count, out)
            else:
                self.k["finish_lin_mean"](self.queue, (n,), None, self.vsum, self.wsum, out)
            vals = self._read(out, np.uint32)
        elif self.mode == "maximum":
            vals = self._read(self.value, np.uint32)
        else:
            assert self.latest is not None
            vals = self._read(self.latest, np.uint32)
        info = np.iinfo(self.dtype)
        return np.clip(vals, info.min, info.max).astype(self.dtype), count > 0, count

    def weights(self) -> np.ndarray:
        """(V,) accumulation weights: float sums for the trilinear mean, hit counts otherwise."""
        if self.interp == "linear" and self.mode == "mean":
            return self._read(self.wsum, np.float32)
        return self._read(self.count, np.uint32)
