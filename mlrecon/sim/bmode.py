"""B-mode synthesis for a linear probe: speckle, PSF, attenuation with TGC, posterior enhancement, log
compression.

Per frame (all vectorised): the image grid (rows = depth, columns = lateral) is placed in the phantom by the
probe pose and the image-to-probe transform; the labels there give per-pixel echogenicity and attenuation.
Scatterers are circular complex Gaussian (fully developed speckle), fixed in the tissue (a hashed random field
integrated over the elevational beam, so nearby frames share speckle) and scaled by the echogenicity,
convolved with a separable Gaussian point-spread function (axial sigma from the pulse length, lateral from
the beam width), so the envelope is Rayleigh distributed and spatially correlated. Specular echoes are added
at label boundaries. Attenuation accumulates down each column with a per-label coefficient (dB/cm/MHz); the
TGC compensates the nominal tissue attenuation, so regions under a low-attenuation vessel come out brighter
(posterior enhancement). Where a column meets air (label 0) the beam is not coupled and it goes black below.
Finally ``20 log10`` with a ``dynamic_range_db`` window maps the envelope to uint8.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from mlrecon.sim.phantom import BACKGROUND, LESION, REFLECTOR, TISSUE, VESSEL, WATER

# Attenuation, dB / cm / MHz (one way) per label: soft tissue 0.5, lesions a bit more, blood and water
# almost none, a reflector (tank bottom, wire) shadows what is below.
ATTENUATION = {BACKGROUND: 0.0, TISSUE: 0.5, LESION: 0.7, VESSEL: 0.15, WATER: 0.002, REFLECTOR: 2.0}
# Echogenicity (relative scatterer amplitude) of labels without per-instance values.
ECHO = {BACKGROUND: 0.0, TISSUE: 1.0, LESION: 0.4, VESSEL: 0.02, WATER: 0.003, REFLECTOR: 12.0}


@dataclasses.dataclass(frozen=True)
class UltrasoundConfig:
    """Linear-array B-mode geometry and acquisition.

    Attributes
    ----------
    width_m, depth_m : float
        Field of view: array width (lateral) and imaging depth, metres.
    columns, rows : int
        Image size, pixels (``spacing = width_m / columns`` laterally, ``depth_m / rows`` axially).
    frequency_hz : float
        Centre frequency (sets the attenuation in dB).
    axial_psf_m, lateral_psf_m : float
        Gaussian PSF standard deviations, metres.
    dynamic_range_db : float
        Log-compression window.
    gain_db : float
        Overall gain (tissue speckle mean lands mid-grey).
    tgc_fraction : float
        Share of the nominal tissue attenuation that the TGC compensates.
    frame_rate_hz : float
        B-mode frame rate.
    """

    width_m: float = 0.038
    depth_m: float = 0.040
    columns: int = 256
    rows: int = 270
    frequency_hz: float = 7.5e6
    axial_psf_m: float = 0.0002
    lateral_psf_m: float = 0.00045
    dynamic_range_db: float = 55.0
    gain_db: float = 0.0
    tgc_fraction: float = 0.95
    frame_rate_hz: float = 20.0

    @property
    def spacing(self) -> tuple[float, float]:
        """(lateral, axial) pixel size, metres."""
        return self.width_m / self.columns, self.depth_m / self.rows

    def image_to_probe(self) -> np.ndarray:
        """Nominal T_P_I (4, 4): pixel (u, v, 0, 1) -> probe metres.

        Column u runs along +x of {P} centred on the face centre, row v along +z from the face (row 0 at
        the face); the image's third axis is -y of {P} (so the 3x3 part is a scaled rotation).
        """
        sx, sz = self.spacing
        T = np.eye(4)
        T[:3, 0] = (sx, 0.0, 0.0)
        T[:3, 1] = (0.0, 0.0, sz)
        T[:3, 2] = (0.0, -sx, 0.0)
        T[:3, 3] = (-0.5 * (self.columns - 1) * sx, 0.0, 0.0)
        return T

    def pixel_grid(self) -> np.ndarray:
        """(rows, columns, 4) homogeneous pixel coordinates (u, v, 0, 1)."""
        v, u = np.mgrid[0 : self.rows, 0 : self.columns].astype(float)
        return np.stack([u, v, np.zeros_like(u), np.ones_like(u)], axis=-1)


def _splitmix(idx: np.ndarray, seed: int) -> np.ndarray:
    """splitmix64 hash of integer cell indices (..., 3) int64 and ``seed`` -> (...) uint64."""
    u = idx.view(np.uint64)
    with np.errstate(over="ignore"):
        h = (
            u[..., 0] * np.uint64(0x9E3779B97F4A7C15)
            ^ u[..., 1] * np.uint64(0xC2B2AE3D27D4EB4F)
            ^ u[..., 2] * np.uint64(0x165667B19E3779F9)
            ^ np.uint64(seed & 0xFFFFFFFFFFFFFFFF)
        )
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return h


_U24 = np.float32(np.sqrt(12.0) / 2.0**24)
_HALF = np.float32(np.sqrt(3.0))


def _hashed_parts(cells: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Real and imaginary parts (float32) of :func:`hashed_scatterers`."""
    h = _splitmix(cells, seed)
    re = (h >> np.uint64(40)).astype(np.float32)
    re *= _U24
    re -= _HALF
    im = (h & np.uint64(0xFFFFFF)).astype(np.float32)
    im *= _U24
    im -= _HALF
    return re, im


def hashed_scatterers(cells: np.ndarray, seed: int) -> np.ndarray:
    """A fixed random field: one complex scatterer per integer cell (..., 3), components uniform with zero
    mean and unit variance (two 24-bit fields of the cell's hash). Sums of many of them (the PSF and the
    elevational beam) are circular complex Gaussian, i.e. fully developed speckle."""
    re, im = _hashed_parts(cells, seed)
    return re + np.complex64(1j) * im


def tissue_scatterers(
    points: np.ndarray,
    elevation: np.ndarray,
    seed: int,
    *,
    beam_sigma_m: float = 0.00035,
    cell: float = 0.00015,
) -> np.ndarray:
    """Tissue-locked scatterers seen by each pixel, integrated over the elevational beam profile.

    The tissue holds one scatterer per ``cell``-metre cube (:func:`hashed_scatterers`), so the same tissue
    point always scatters the same way whatever the probe pose.

    Parameters
    ----------
    points : ndarray
        (rows, columns, 3) pixel centres in the phantom (or reference) frame, metres.
    elevation : ndarray
        (3,) unit elevation direction of the image plane in that frame.
    seed : int
        Seeds the tissue's scatterer field (fixed for a recording).
    beam_sigma_m : float
        Gaussian elevational beam profile std, metres (about 0.8 mm FWHM slice thickness).
    cell : float
        Scatterer cell size, metres; the beam is sampled every ``cell`` over +-1.2 sigma.

    Returns
    -------
    ndarray
        (rows, columns) complex64, unit variance per component: frames from nearby poses share their
        speckle, frames a beam width apart decorrelate.
    """
    e = np.asarray(elevation, float)
    e = e / np.linalg.norm(e)
    n = int(np.ceil(1.2 * beam_sigma_m / cell))
    offs = np.arange(-n, n + 1)
    w = np.exp(-0.5 * (offs * cell / beam_sigma_m) ** 2)
    w /= np.sqrt(np.sum(w * w))
    q = (np.asarray(points, float) / cell).astype(np.float32)  # cell units; float32 is exact enough here
    e32 = e.astype(np.float32)
    acc_re = np.zeros(q.shape[:-1], np.float32)
    acc_im = np.zeros(q.shape[:-1], np.float32)
    for o, wk in zip(offs, w, strict=True):
        cells = np.floor(q + np.float32(o) * e32).astype(np.int64)
        re, im = _hashed_parts(cells, seed)
        acc_re += np.float32(wk) * re
        acc_im += np.float32(wk) * im
    return acc_re + np.complex64(1j) * acc_im


def synthesize(
    labels: np.ndarray,
    echo: np.ndarray,
    config: UltrasoundConfig,
    rng: np.random.Generator,
    attenuation: np.ndarray | None = None,
    scatterers: np.ndarray | None = None,
) -> np.ndarray:
    """One B-mode frame.

    Parameters
    ----------
    labels : ndarray
        (rows, columns) uint8 labels at the pixel centres (row 0 at the transducer face).
    echo : ndarray
        (rows, columns) float relative echogenicity (tissue = 1).
    config : UltrasoundConfig
    rng : numpy.random.Generator
        Speckle source.
    attenuation : ndarray, optional
        (rows, columns) dB/cm/MHz; default from :data:`ATTENUATION` by label.
    scatterers : ndarray, optional
        (rows, columns) complex unit-variance scatterers (:func:`tissue_scatterers`); default fresh ones
        from ``rng``.

    Returns
    -------
    ndarray
        (rows, columns) uint8 B-mode image.
    """
    H, W = labels.shape
    sx, sz = config.spacing
    if attenuation is None:
        lut = np.zeros(256)
        for k, a in ATTENUATION.items():
            lut[k] = a
        attenuation = lut[labels]
    # Coupling: once a column meets air it carries nothing further down.
    coupled = np.cumprod(labels != BACKGROUND, axis=0).astype(bool)
    amp = np.where(coupled, echo, 0.0).astype(np.float32)
    # Specular echoes at boundaries between different labels (walls of vessels and lesions, wires).
    edge = np.zeros((H, W), bool)
    edge[1:] |= labels[1:] != labels[:-1]
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge &= coupled & (labels != BACKGROUND)
    amp = (amp + np.float32(1.5) * edge).astype(np.float32)
    if scatterers is None:
        scat = rng.standard_normal((H, W), dtype=np.float32) + 1j * rng.standard_normal(
            (H, W), dtype=np.float32
        )
    else:
        scat = scatterers
    # Reflectors (wires, a tank bottom) are specular: a coherent echo, not speckle, so their blobs are
    # centred on them. The amplitude of 1.4 matches the RMS of a speckle scatterer.
    scat = np.where(labels == REFLECTOR, np.complex64(1.4), scat).astype(np.complex64)
    field = scat * amp
    sig = (config.axial_psf_m / sz, config.lateral_psf_m / sx)
    re = ndimage.gaussian_filter(field.real, sig, mode="constant")
    im = ndimage.gaussian_filter(field.imag, sig, mode="constant")
    env = np.sqrt(re * re + im * im)
    # Normalise so that tissue (echo 1) has unit RMS envelope whatever the PSF size.
    env /= np.float32(np.sqrt(2.0 / (4.0 * np.pi * sig[0] * sig[1])))
    # Round-trip attenuation down each column and the TGC that compensates nominal tissue.
    f_mhz = config.frequency_hz / 1e6
    att_db = 2.0 * np.cumsum(attenuation * f_mhz * (sz * 100.0), axis=0)
    depth_cm = (np.arange(H) + 0.5) * sz * 100.0
    tgc_db = config.tgc_fraction * 2.0 * ATTENUATION[TISSUE] * f_mhz * depth_cm
    gain = 10.0 ** ((tgc_db[:, None] - att_db + config.gain_db) / 20.0)
    env = env * gain.astype(np.float32)
    # Electronic noise floor, then log compression: tissue RMS at 45 % of the window (grey 115).
    floor = np.float32(10 ** (-config.dynamic_range_db / 20.0) * 0.5)
    env = np.sqrt(env * env + floor * floor * rng.random((H, W), dtype=np.float32))
    db = 20.0 * np.log10(np.maximum(env, 1e-12))
    img = (db / config.dynamic_range_db + 0.45) * 255.0
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def label_echo(labels: np.ndarray, instance: np.ndarray, echo_table: np.ndarray | None) -> np.ndarray:
    """Per-pixel echogenicity from labels and phantom instance ids (instance >= 0 uses ``echo_table``)."""
    lut = np.zeros(256)
    for k, e in ECHO.items():
        lut[k] = e
    echo = lut[labels]
    if echo_table is not None:
        has = (instance >= 0) & ((labels == TISSUE) | (labels == LESION))
        echo = np.where(has, echo_table[np.clip(instance, 0, len(echo_table) - 1)], echo)
    return echo
