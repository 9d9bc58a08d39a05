"""Compounding: turn hits into voxel values (numpy reference), in our exact modes and PLUS's arithmetic.

Our modes (the OpenCL kernels implement the same, exactly for nearest voxel):

* ``latest``: the last hit of a voxel in paste order wins (for linear hits only corners of weight >= 1/8).
* ``maximum``: the largest value (linear: corners of weight >= 1/8).
* ``mean``: the weighted mean ``sum(w * value) / sum(w)``, rounded half up for integer volumes; nearest-voxel
  sums are integers, so the result is exact and independent of the order.

PLUS's arithmetic (``vtkPlusPasteSliceIntoVolume``, used to reproduce PLUS's volumes) differs for MEAN: it
keeps the voxel value in the volume's integer type and a 16-bit accumulation buffer (256 per unit weight) and
updates them hit by hit: ``out = (in * 256 + out * acc) / (acc + 256)`` in integer division (truncation) for
nearest voxel, and ``out = round((w * in + r * out) / (w + r))`` with ``r = acc / 256`` for linear. The
truncation biases PLUS's NN_MEAN volumes darker by about (hits + 1) / 4 grey levels; reproducing it needs the
hits of each voxel in order, which :func:`plus_mean` does in rounds (all voxels' k-th hits at once).
"""

from __future__ import annotations

import numpy as np

from mlrecon.compound.hits import Hits

ACC_UNIT = 256
ACC_MAX = 65535
ACC_THRESHOLD = 65279


class Accumulator:
    """Running state of a reconstruction on the numpy backend.

    Parameters
    ----------
    n_voxels : int
    mode : {"latest", "mean", "maximum"}
    plus_arithmetic : bool
        Reproduce PLUS's integer arithmetic (see module docstring) instead of the exact mean.
    dtype : numpy dtype
        Output value type (the frames' type).

    Attributes
    ----------
    value : ndarray
        (V,) current voxel values (latest / maximum / PLUS mean), output dtype (float64 sums for our mean).
    weight : ndarray
        (V,) float64 sum of weights (our mean and coverage) or uint16 PLUS accumulation buffer.
    hits : ndarray
        (V,) uint32 number of hits (coverage).
    """

    def __init__(
        self,
        n_voxels: int,
        mode: str,
        *,
        plus_arithmetic: bool = False,
        dtype: np.dtype | type = np.uint8,
        fixed_point: bool = True,
    ) -> None:
        if mode not in ("latest", "mean", "maximum"):
            raise ValueError(f"unknown compounding mode {mode!r}")
        self.mode = mode
        self.plus = plus_arithmetic
        self.fixed_point = fixed_point
        self.dtype = np.dtype(dtype)
        self.n_voxels = int(n_voxels)
        self.hits = np.zeros(n_voxels, np.uint32)
        self.integer_sums = True  # nearest-voxel only so far: sums and weights are exact integers
        if mode == "mean" and not plus_arithmetic:
            self.sum = np.zeros(n_voxels, np.float64)
            self.weight = np.zeros(n_voxels, np.float64)
            self.value = np.zeros(0, self.dtype)
        else:
            self.value = np.zeros(n_voxels, self.dtype)
            self.weight = np.zeros(n_voxels, np.uint16 if plus_arithmetic else np.float64)
            self.sum = np.zeros(0)

    def add(self, hits: Hits) -> None:
        """Fold a batch of hits (in paste order) into the state."""
        if len(hits) == 0:
            return
        self.hits += np.bincount(hits.voxel, minlength=self.n_voxels).astype(np.uint32)
        if self.mode == "mean" and not self.plus:
            w = None if hits.weight is None else hits.weight
            self.integer_sums &= w is None
            vals = hits.value.astype(np.float64)
            self.sum += np.bincount(
                hits.voxel, weights=vals if w is None else vals * w, minlength=self.n_voxels
            )
            self.weight += (
                np.bincount(hits.voxel, minlength=self.n_voxels).astype(np.float64)
                if w is None
                else np.bincount(hits.voxel, weights=w, minlength=self.n_voxels)
            )
        elif self.mode == "mean":
            plus_mean(self.value, self.weight, hits, fixed_point=self.fixed_point)
        elif self.mode == "maximum":
            np.maximum.at(self.value, hits.voxel, hits.value.astype(self.dtype))
            self._mark(hits)
        else:
            last = last_occurrence(hits.voxel)
            self.value[hits.voxel[last]] = hits.value[last]
            self._mark(hits)

    def _mark(self, hits: Hits) -> None:
        """Accumulation buffer for LATEST / MAXIMUM (what hole filling reads as 'known')."""
        if self.plus:
            if hits.weight is None:
                self.weight[hits.voxel] = ACC_UNIT
            elif self.mode == "maximum":
                # PLUS marks a voxel only when a corner raised its value: known iff the maximum is > 0.
                self.weight[:] = np.where(self.value > 0, np.maximum(self.weight, 1), self.weight)
            else:
                self.weight[hits.voxel] = ACC_UNIT
        else:
            w = np.ones(len(hits)) if hits.weight is None else hits.weight
            self.weight += np.bincount(hits.voxel, weights=w, minlength=self.n_voxels)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(values, known): (V,) voxel values in the output dtype and (V,) bool of voxels that got data."""
        if self.mode == "mean" and not self.plus:
            known = self.weight > 0
            if self.integer_sums and np.issubdtype(self.dtype, np.integer):
                # Round half up in integers, exactly as the OpenCL kernel: (2 s + c) // (2 c).
                s = self.sum.astype(np.int64)
                c = self.weight.astype(np.int64)
                q = np.zeros(self.n_voxels, np.int64)
                q[known] = (2 * s[known] + c[known]) // (2 * c[known])
                info = np.iinfo(self.dtype)
                return np.clip(q, info.min, info.max).astype(self.dtype), known
            out = np.zeros(self.n_voxels, np.float64)
            out[known] = self.sum[known] / self.weight[known]
            return _to_dtype(out, self.dtype), known
        return self.value.copy(), self.weight > 0


def _to_dtype(x: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.floor(x + 0.5), info.min, info.max).astype(dtype)
    return x.astype(dtype)


def last_occurrence(voxel: np.ndarray) -> np.ndarray:
    """Indices of the last hit of each distinct voxel (ascending by voxel)."""
    rev = voxel[::-1]
    _, first_in_rev = np.unique(rev, return_index=True)
    return len(voxel) - 1 - first_in_rev


def _rounds(voxel: np.ndarray) -> list[np.ndarray]:
    """Split hit positions into rounds: round k holds every voxel's k-th hit (paste order kept per voxel)."""
    order = np.argsort(voxel, kind="stable")
    sv = voxel[order]
    starts = np.flatnonzero(np.r_[True, sv[1:] != sv[:-1]])
    group_start = np.repeat(starts, np.diff(np.r_[starts, len(sv)]))
    rank = np.arange(len(sv)) - group_start
    by_rank = np.argsort(rank, kind="stable")
    counts = np.bincount(rank)
    return np.split(order[by_rank], np.cumsum(counts)[:-1])


def plus_mean(value: np.ndarray, acc: np.ndarray, hits: Hits, *, fixed_point: bool = True) -> None:
    """PLUS's incremental MEAN on integer (or float) values with a uint16 accumulation buffer, in place.

    Parameters
    ----------
    value : ndarray
        (V,) voxel values (uint8/uint16/float32), updated in place.
    acc : ndarray
        (V,) uint16 accumulation buffer (256 per unit weight), updated in place.
    hits : Hits
        In paste order; nearest-voxel hits have ``weight`` None.
    """
    integer = np.issubdtype(value.dtype, np.integer)
    for sel in _rounds(hits.voxel):
        vox = hits.voxel[sel]
        vin = hits.value[sel].astype(np.float64)
        out = value[vox].astype(np.float64)
        a = acc[vox].astype(np.int64)
        if hits.weight is None:
            normal = a <= ACC_THRESHOLD
            newa = a + ACC_UNIT
            if integer:
                num = vin.astype(np.int64) * ACC_UNIT + out.astype(np.int64) * a
                res = np.where(normal, num // newa, np.trunc(0.99609375 * vin + 0.00390625 * out))
            else:
                res = np.where(normal, (vin * ACC_UNIT + out * a) / newa, 0.99609375 * vin + 0.00390625 * out)
            value[vox] = res.astype(value.dtype)
            acc[vox] = np.where(normal, np.minimum(newa, ACC_MAX), a).astype(np.uint16)
        elif integer and fixed_point:
            # PLUS's 18.14 fixed point (FULL optimization): f and r = acc / 256 as raw fixed values,
            # (f in + r out) / (f + r) by fixed division (rint of the quotient in 1/16384), then round().
            one = 1 << 14
            f = np.rint(hits.weight[sel] * one).astype(np.int64)
            r = a * (one // ACC_UNIT)
            tot = f + r
            num = f * vin.astype(np.int64) + r * out.astype(np.int64)
            q = np.rint(num.astype(np.float64) / tot * one).astype(np.int64)
            value[vox] = ((q + one // 2) >> 14).astype(value.dtype)
            newa = tot * ACC_UNIT
            acc[vox] = np.where(newa < ACC_MAX * one, (newa + one // 2) >> 14, ACC_MAX).astype(np.uint16)
        else:
            f = hits.weight[sel]
            r = a / float(ACC_UNIT)
            tot = f + r
            res = (f * vin + r * out) / tot
            value[vox] = (np.floor(res + 0.5) if integer else res).astype(value.dtype)
            newa = tot * ACC_UNIT
            acc[vox] = np.where(newa < ACC_MAX, np.floor(newa + 0.5), ACC_MAX).astype(np.uint16)
