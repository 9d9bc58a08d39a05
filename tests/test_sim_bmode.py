"""B-mode synthesis: speckle statistics, PSF correlation, vessels, enhancement, attenuation, coupling."""

from __future__ import annotations

import numpy as np
import pytest

from mlrecon.sim.bmode import UltrasoundConfig, label_echo, synthesize
from mlrecon.sim.phantom import BACKGROUND, TISSUE, VESSEL

CFG = UltrasoundConfig()


def tissue() -> np.ndarray:
    return np.full((CFG.rows, CFG.columns), TISSUE, np.uint8)


def run(labels: np.ndarray, seed: int = 0, cfg: UltrasoundConfig = CFG) -> np.ndarray:
    inst = np.where(labels == TISSUE, 0, -1).astype(np.int16)
    echo = label_echo(labels, inst, np.array([1.0]))
    return synthesize(labels, echo, cfg, np.random.default_rng(seed)).astype(float)


def test_log_rayleigh_speckle_statistics() -> None:
    img = run(tissue())
    mid = img[40:230, 20:-20]
    # Log-compressed Rayleigh amplitude: std of 20 log10(A) is 5.57 dB, in grey levels 5.57 / DR * 255.
    expected = 5.57 / CFG.dynamic_range_db * 255
    assert np.mean(mid.std(axis=1)) == pytest.approx(expected, rel=0.12)
    # Mid-grey tissue, roughly flat with depth after TGC.
    rows = mid.mean(axis=1)
    assert 90 < rows.mean() < 150 and abs(rows[:40].mean() - rows[-40:].mean()) < 12


def test_speckle_is_spatially_correlated_and_random() -> None:
    img = run(tissue())
    a = img[40:230, 20:-20] - img[40:230, 20:-20].mean()

    def corr(dx: int, dy: int) -> float:
        x = a[: a.shape[0] - dy, : a.shape[1] - dx]
        y = a[dy:, dx:]
        return float(np.mean(x * y) / np.sqrt(np.mean(x * x) * np.mean(y * y)))

    assert corr(1, 0) > 0.5 and corr(0, 1) > 0.3  # correlated by the PSF
    assert abs(corr(20, 0)) < 0.1 and abs(corr(0, 20)) < 0.1  # decorrelated farther away
    assert not np.array_equal(img, run(tissue(), seed=1))


def test_vessel_anechoic_with_posterior_enhancement() -> None:
    lab = tissue()
    v, u = np.mgrid[0 : CFG.rows, 0 : CFG.columns]
    vessel = (u - 128) ** 2 + (v - 80) ** 2 <= 30**2
    lab[vessel] = VESSEL
    imgs = np.mean([run(lab, s) for s in range(4)], axis=0)
    assert imgs[vessel].mean() < imgs[~vessel].mean() - 60
    below = imgs[150:260, 110:146].mean()
    beside = np.concatenate([imgs[150:260, 20:56].ravel(), imgs[150:260, 200:236].ravel()]).mean()
    assert below > beside + 5


def test_attenuation_without_tgc_darkens_with_depth() -> None:
    cfg = UltrasoundConfig(tgc_fraction=0.0)
    img = run(tissue(), cfg=cfg)
    assert img[:40].mean() > img[-40:].mean() + 40


def test_no_coupling_is_black() -> None:
    lab = tissue()
    lab[:5, :100] = BACKGROUND  # probe lifted over the left part
    img = run(lab)
    assert img[:, :90].max() == 0
    assert img[20:, 120:].mean() > 60


def test_image_to_probe_geometry() -> None:
    T = CFG.image_to_probe()
    sx, sz = CFG.spacing
    centre = T @ np.array([(CFG.columns - 1) / 2, 0, 0, 1])
    assert np.allclose(centre[:3], 0)
    corner = T @ np.array([0, CFG.rows, 0, 1])
    assert np.allclose(corner[:3], [-(CFG.columns - 1) / 2 * sx, 0, CFG.rows * sz])
    M = T[:3, :3] / np.array([sx, sz, sx])
    assert np.allclose(M.T @ M, np.eye(3)) and np.linalg.det(M) > 0
    assert CFG.width_m == pytest.approx(0.038) and CFG.depth_m == pytest.approx(0.040)


def run_scat(scat: np.ndarray) -> np.ndarray:
    lab = tissue()
    inst = np.zeros(lab.shape, np.int16)
    echo = label_echo(lab, inst, np.array([1.0]))
    return synthesize(lab, echo, CFG, np.random.default_rng(0), scatterers=scat).astype(float)[40:230, 20:-20]


def test_tissue_locked_speckle() -> None:
    from mlrecon.sim.bmode import hashed_scatterers, tissue_scatterers

    rng = np.random.default_rng(0)
    cells = rng.integers(-(10**6), 10**6, (200_000, 3))
    z = hashed_scatterers(cells, 11)
    assert abs(z.real.std() - 1) < 0.01 and abs(z.imag.std() - 1) < 0.01
    assert abs(z.real.mean()) < 0.01 and abs(np.mean(z.real * z.imag)) < 0.01
    assert np.array_equal(z, hashed_scatterers(cells, 11))
    assert not np.array_equal(z, hashed_scatterers(cells, 12))
    # An image plane (x lateral, z depth) at y = y0, elevation along y.
    v, u = np.mgrid[0 : CFG.rows, 0 : CFG.columns].astype(float)
    sx, sz = CFG.spacing

    def plane(y0: float) -> np.ndarray:
        return np.stack([u * sx, np.full_like(u, y0), 0.05 - v * sz], axis=-1)

    e = np.array([0.0, 1.0, 0.0])
    s0 = tissue_scatterers(plane(0.01), e, 3)
    assert abs(np.mean(np.abs(s0) ** 2) - 2.0) < 0.1  # unit variance per component

    def corr(dy: float) -> float:
        a, b = run_scat(s0), run_scat(tissue_scatterers(plane(0.01 + dy), e, 3))
        a, b = a - a.mean(), b - b.mean()
        return float(np.mean(a * b) / np.sqrt(np.mean(a * a) * np.mean(b * b)))

    assert corr(0.0) > 0.98  # the same pose sees the same speckle
    assert 0.4 < corr(0.0003) < 0.95  # within the beam: partly shared
    assert corr(0.002) < 0.1  # beyond the beam: independent
