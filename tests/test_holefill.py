"""Hole filling: PLUS's methods against brute-force loops, OpenCL against numpy, the gradient-aware fill."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mlrecon.compound.holefill import STICKS, fill_holes, gradient_aware_fill, kernel_fill, stick_fill
from mlrecon.compound.plus_config import HoleFillingElement as E


def _sparse(shape=(9, 10, 11), frac=0.35, seed=0):
    rng = np.random.default_rng(seed)
    vol = (rng.random(shape) * 255).astype(np.uint8)
    known = rng.random(shape) < frac
    vol[~known] = 0
    return vol, known


def _stick_loop(vol, known, z, y, x, limit, n_sticks):
    nz, ny, nx = vol.shape
    vals, scores = [], []
    for dx, dy, dz in STICKS:
        fwd = rvs = 0
        for j in range(1, limit):
            xx, yy, zz = x + j * dx, y + j * dy, z + j * dz
            if not (0 <= xx < nx and 0 <= yy < ny and 0 <= zz < nz):
                break
            if known[zz, yy, xx]:
                fwd, fv = j, float(vol[zz, yy, xx])
                break
        if fwd:
            for j in range(1, limit - fwd):
                xx, yy, zz = x - j * dx, y - j * dy, z - j * dz
                if not (0 <= xx < nx and 0 <= yy < ny and 0 <= zz < nz):
                    break
                if known[zz, yy, xx]:
                    rvs, rv = j, float(vol[zz, yy, xx])
                    break
        if fwd and rvs:
            tot = fwd + rvs + 1
            wf = (rvs + 1) / tot
            vals.append(math.trunc((1 - wf) * rv + wf * fv))
            scores.append(1.0 / (tot * math.sqrt(dx * dx + dy * dy + dz * dz)))
        else:
            vals.append(0)
            scores.append(0.0)
    used, sw, swv = 0, 0.0, 0.0
    while used < n_sticks:
        best = max(scores)
        if best == 0:
            break
        for i, s in enumerate(scores):
            if s == best:
                swv += vals[i] * s
                sw += s
                used += 1
                scores[i] = 0.0
    return (math.trunc(swv / sw), True) if sw else (0, False)


@pytest.mark.parametrize("limit,n_sticks", [(9, 1), (4, 3)])
def test_stick_matches_plus_loop(limit: int, n_sticks: int) -> None:
    vol, known = _sparse()
    holes = np.nonzero(~known)
    vals, ok = stick_fill(vol, known, holes, limit, n_sticks)
    for k in range(0, holes[0].size, 7):
        z, y, x = (int(h[k]) for h in holes)
        want, good = _stick_loop(vol, known, z, y, x, limit, n_sticks)
        assert bool(ok[k]) == good
        if good:
            assert int(vals[k]) == want


def test_gaussian_and_ratio_rule_match_loop() -> None:
    vol, known = _sparse(frac=0.2, seed=1)
    el = E(type="GAUSSIAN", size=3, stdev=0.8, min_ratio=0.1)
    holes = np.nonzero(~known)
    vals, ok = kernel_fill(vol, known, known.astype(np.uint16), holes, el)
    nz, ny, nx = vol.shape
    for k in range(0, holes[0].size, 11):
        z, y, x = (int(h[k]) for h in holes)
        s = w = 0.0
        n = 0
        for dz in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    zz, yy, xx = z + dz, y + dy, x + dx
                    if 0 <= zz < nz and 0 <= yy < ny and 0 <= xx < nx and known[zz, yy, xx]:
                        g = float(np.float32(math.exp(-(dx * dx + dy * dy + dz * dz) / (2 * 0.8**2))))
                        s += g * float(vol[zz, yy, xx])
                        w += g
                        n += 1
        good = w > 0 and n / 27 > 0.1
        assert bool(ok[k]) == good
        if good:
            assert int(vals[k]) == math.trunc(s / w)


def test_elements_chain_in_order_and_keep_known() -> None:
    vol, known = _sparse(frac=0.1, seed=2)
    acc = known.astype(np.uint16)
    chain = [
        E(type="STICK", stick_length_limit=3, number_of_sticks=1),
        E(type="NEAREST_NEIGHBOR", size=5, min_ratio=0.0),
    ]
    out = fill_holes(vol, acc, chain)
    np.testing.assert_array_equal(out[known], vol[known])
    first = fill_holes(vol, acc, chain[:1])
    stick_set = (first != 0) & ~known
    np.testing.assert_array_equal(out[stick_set], first[stick_set])  # later elements do not overwrite
    assert np.count_nonzero(out[~known]) > np.count_nonzero(first[~known])


def test_gradient_aware_keeps_edges_sharper_than_isotropic() -> None:
    n = 24
    z, y, x = np.mgrid[0:n, 0:n, 0:n]
    truth = np.where(x + 0.5 * y < 16, 200, 40).astype(np.uint8)  # an oblique edge
    known = (z % 4) == 0  # frames every 4 slices, the rest holes
    vol = np.where(known, truth, 0).astype(np.uint8)
    g, newly = gradient_aware_fill(vol, known, max_distance=4)
    iso, _ = gradient_aware_fill(vol, known, max_distance=4, anisotropy=0.0)
    assert newly[~known].all()
    err_g = np.abs(g.astype(int) - truth)[~known].mean()
    err_i = np.abs(iso.astype(int) - truth)[~known].mean()
    assert err_g < err_i
    assert err_g < 3.0


def test_opencl_stick_exact_and_gradient_within_rounding() -> None:
    pytest.importorskip("pyopencl")
    from mlrecon.compound.holefill_opencl import gradient_aware_fill_opencl, stick_fill_opencl
    from mlrecon.compound.opencl_backend import device_name
    from mlrecon.errors import UserError

    try:
        device_name()
    except UserError as e:
        pytest.skip(str(e))
    vol, known = _sparse(shape=(20, 23, 25), frac=0.3, seed=3)
    holes = np.nonzero(~known)
    v, ok = stick_fill(vol, known, holes, 6, 2)
    full, newly = stick_fill_opencl(vol, known, 6, 2)
    np.testing.assert_array_equal(newly[holes], ok)
    np.testing.assert_array_equal(full[holes][ok], v[ok])
    a, na = gradient_aware_fill(vol, known, max_distance=3)
    b, nb = gradient_aware_fill_opencl(vol, known, max_distance=3)
    np.testing.assert_array_equal(na, nb)
    d = np.abs(a.astype(int) - b.astype(int))
    assert d.max() <= 1 and np.count_nonzero(d) <= 1e-3 * d.size


def test_opencl_band_leaves_far_holes_and_matches_numpy() -> None:
    """Only the band within reach is processed on the device: far holes stay 0, the rest match numpy."""
    pytest.importorskip("pyopencl")
    from mlrecon.compound.holefill_opencl import band, stick_fill_opencl
    from mlrecon.compound.opencl_backend import device_name
    from mlrecon.errors import UserError

    try:
        device_name()
    except UserError as e:
        pytest.skip(str(e))
    vol, known = _sparse(shape=(30, 21, 37), frac=0.5, seed=4)
    known[:, :, 20:] = False  # a slab far from data: 17 columns of holes
    vol[~known] = 0
    idx = band(known, 3)
    z, y, x = np.unravel_index(idx, known.shape)
    assert x.max() == 22 and not known.reshape(-1)[idx].any()
    holes = np.nonzero(~known)
    v, ok = stick_fill(vol, known, holes, 5, 1)
    full, newly = stick_fill_opencl(vol, known, 5, 1)
    np.testing.assert_array_equal(newly[holes], ok)
    np.testing.assert_array_equal(full[holes][ok], v[ok])
    assert not newly[:, :, 23:].any()
    acc = known.astype(np.uint16)
    for el in (E(type="STICK", stick_length_limit=5, number_of_sticks=2), E(type="GRADIENT_AWARE", size=4)):
        a = fill_holes(vol, acc, [el])
        b = fill_holes(vol, acc, [el], backend="opencl")
        d = np.abs(a.astype(int) - b.astype(int))
        if el.type == "STICK":  # a stick needs data on both sides: nothing beyond the data's edge
            np.testing.assert_array_equal(a, b)
            assert not b[:, :, 20:].any()
        else:  # four layers reach columns 20..23
            assert d.max() <= 1 and np.count_nonzero(d) <= 1e-3 * d.size
            assert not b[:, :, 24:].any() and b[:, :, 20:24].all()
