"""Spatial calibration of PLUS sequence files against a PLUS configuration (what fCal does, and a refinement).

:func:`calibrate_spatial` reads the phantom, its registration and the segmentation parameters from the
configuration, segments every frame of the calibration and validation sequences, fits ImageToProbe and
reports PLUS-comparable errors. Frames that cannot be used are counted by reason, never fatal.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mlrecon.calib import spatial as sp
from mlrecon.calib.nwire import NWireGeometry
from mlrecon.calib.pattern_match import match_pattern
from mlrecon.calib.wire_segmentation import SegmentationParams, find_dots
from mlrecon.errors import UserError
from mlrecon.io.plus_config import PlusConfig
from mlrecon.io.plus_sequence import PlusSequence

Progress = Callable[[int, int], None]


def images_mf(seq: PlusSequence) -> np.ndarray:
    """Frames flipped to PLUS's MF orientation (``(N, H, W)``), from ``UltrasoundImageOrientation``."""
    imgs = seq.images
    o = (seq.orientation or "MF").upper()
    if len(o) >= 1 and o[0] == "U":
        imgs = imgs[:, :, ::-1]
    if len(o) >= 2 and o[1] == "N":
        imgs = imgs[:, ::-1, :]
    return np.ascontiguousarray(imgs)


def relative_transform(seq: PlusSequence, frm: str, to: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame ``frm -> to`` (mm): stored directly, inverted, or through a common frame (e.g. Tracker).

    Returns
    -------
    matrices : np.ndarray
        ``(N, 4, 4)``.
    valid : np.ndarray
        ``(N,)`` bool.

    Raises
    ------
    UserError
        If the sequence holds no transform linking the two frames.
    """
    names = seq.transform_names()
    if f"{frm}To{to}" in names:
        return seq.transform(f"{frm}To{to}")
    if f"{to}To{frm}" in names:
        m, ok = seq.transform(f"{to}To{frm}")
        return np.linalg.inv(m), ok
    for name in names:
        if name.startswith(f"{frm}To"):
            common = name[len(frm) + 2 :]
            if f"{to}To{common}" in names:
                a, oka = seq.transform(name)
                b, okb = seq.transform(f"{to}To{common}")
                return np.linalg.inv(b) @ a, oka & okb
    have = ", ".join(names) or "none"
    raise UserError(
        f"{seq.name} has no {frm}To{to}Transform (nor {frm}To<X> and {to}To<X>); transforms present: {have}"
    )


@dataclass
class SegmentedFrames:
    """Dots and poses of the frames where the whole phantom was found."""

    indices: np.ndarray
    dots_px: np.ndarray
    t_probe_phantom: np.ndarray
    total: int
    skipped: Counter[str] = field(default_factory=Counter)

    @property
    def segmented(self) -> int:
        return int(len(self.indices))


def segment_sequence(
    seq: PlusSequence,
    geometry: NWireGeometry,
    params: SegmentationParams,
    t_reference_phantom: np.ndarray,
    probe: str = "Probe",
    reference: str = "Reference",
    progress: Progress | None = None,
) -> SegmentedFrames:
    """Segment every frame; count the others by reason (invalid_pose, invalid_image, too_few_dots,
    no_pattern)."""
    if seq.images.ndim != 3 or seq.images.dtype != np.uint8 or seq.images.shape[1] == 0:
        raise UserError(
            f"{seq.name}: expected 8-bit B-mode frames, found {seq.images.dtype} {seq.images.shape}"
        )
    t_ref_probe, ok = relative_transform(seq, probe, reference)
    imgs = images_mf(seq)
    status = seq.image_status
    skipped: Counter[str] = Counter()
    idx, dots, poses = [], [], []
    n = len(seq)
    for i in range(n):
        if progress is not None:
            progress(i, n)
        if not status[i]:
            skipped["invalid_image"] += 1
            continue
        if not ok[i]:
            skipped["invalid_pose"] += 1
            continue
        cand = find_dots(imgs[i], params)
        if len(cand.xy) < 3 * geometry.n_patterns:
            skipped["too_few_dots"] += 1
            continue
        m = match_pattern(cand, geometry, params)
        if m is None:
            skipped["no_pattern"] += 1
            continue
        idx.append(i)
        dots.append(m)
        poses.append(np.linalg.inv(t_ref_probe[i]) @ t_reference_phantom)
    k = geometry.n_patterns
    return SegmentedFrames(
        np.array(idx, int),
        np.array(dots).reshape(-1, k, 3, 2),
        np.array(poses).reshape(-1, 4, 4),
        n,
        skipped,
    )


@dataclass
class CalibrationFrames:
    """Coordinate frame names used (PLUS's ``vtkPlusProbeCalibrationAlgo`` attributes or defaults)."""

    image: str = "Image"
    probe: str = "Probe"
    phantom: str = "Phantom"
    reference: str = "Reference"

    @classmethod
    def from_config(cls, cfg: PlusConfig) -> CalibrationFrames:
        a = cfg.element_attributes("vtkPlusProbeCalibrationAlgo") or cfg.element_attributes(
            "vtkProbeCalibrationAlgo"
        )
        return cls(
            a.get("ImageCoordinateFrame", "Image"),
            a.get("ProbeCoordinateFrame", "Probe"),
            a.get("PhantomCoordinateFrame", "Phantom"),
            a.get("ReferenceCoordinateFrame", "Reference"),
        )


def calibrate_spatial(
    cfg: PlusConfig,
    calibration: PlusSequence,
    validation: PlusSequence,
    refine: bool = True,
    progress: Callable[[str, int, int], None] | None = None,
    params: SegmentationParams | None = None,
    t_reference_phantom: np.ndarray | None = None,
) -> dict[str, object]:
    """N-wire spatial calibration.

    ``params`` replaces the configuration's segmentation parameters and ``t_reference_phantom`` (mm) its
    PhantomToReference registration (e.g. identity for the simulator, whose reference is the phantom).

    Returns
    -------
    dict
        ``image_to_probe`` (4x4 list, pixels -> mm), ``image_to_probe_lsq`` (PLUS's linear fit),
        ``pre3d_validation_mean_mm``, ``pre3d_validation_std_mm``, ``pre3d_calibration_mean_mm``,
        ``pre3d_calibration_std_mm``, the same for the linear fit (``..._lsq``), ``frames_total``,
        ``frames_segmented``, ``frames_skipped`` (reason -> count) per sequence, ``outlier_frames``.
    """
    phantom = cfg.require_phantom()
    geometry = NWireGeometry.from_phantom(phantom, cfg.name)
    if params is None:
        params = SegmentationParams.from_config(cfg.segmentation, cfg.name)
    names = CalibrationFrames.from_config(cfg)
    if t_reference_phantom is None:
        t_ref_ph = cfg.transform(names.phantom, names.reference)
    else:
        t_ref_ph = np.asarray(t_reference_phantom, float)
    seg_params = params

    def seg(seq: PlusSequence, label: str) -> SegmentedFrames:
        cb = (lambda i, n: progress(label, i, n)) if progress is not None else None
        return segment_sequence(seq, geometry, seg_params, t_ref_ph, names.probe, names.reference, cb)

    cal = seg(calibration, "calibration")
    val = seg(validation, "validation")
    if cal.segmented < sp.MIN_FRAMES:
        raise UserError(
            f"{calibration.name}: the phantom was found in only {cal.segmented} of {cal.total} frames "
            f"({dict(cal.skipped)}), at least {sp.MIN_FRAMES} are needed"
        )
    if val.segmented == 0:
        raise UserError(f"{validation.name}: the phantom was found in none of its {val.total} frames")
    flip_p, flip_w, label_scores = sp.choose_labeling(geometry, cal.dots_px, cal.t_probe_phantom)
    cal.dots_px = sp.relabel(cal.dots_px, flip_p, flip_w)
    val.dots_px = sp.relabel(val.dots_px, flip_p, flip_w)
    weight, cv_scores = (
        sp.select_outer_weight(geometry, cal.dots_px, cal.t_probe_phantom) if refine else (0.0, {})
    )
    t_ref, t_lsq, outliers = sp.fit_and_refine(geometry, cal.dots_px, cal.t_probe_phantom, weight)
    t_final = t_ref if refine else t_lsq

    def pre3d(t: np.ndarray, s: SegmentedFrames) -> tuple[float, float, float]:
        mid = sp.middle_points_probe(geometry, s.dots_px, s.t_probe_phantom)
        return sp.plus_error_statistics(sp.reprojection_errors_3d(t, s.dots_px[:, :, 1], mid))

    v, c = pre3d(t_final, val), pre3d(t_final, cal)
    vl, cl = pre3d(t_lsq, val), pre3d(t_lsq, cal)
    return {
        "image_to_probe": t_final.tolist(),
        "image_to_probe_lsq": t_lsq.tolist(),
        "refined": bool(refine and weight > 0),
        "outer_wire_weight": weight,
        "outer_wire_weight_cv_pre3d_mm": {str(w): v for w, v in cv_scores.items()},
        "pre3d_validation_mean_mm": v[0],
        "pre3d_validation_std_mm": v[1],
        "pre3d_calibration_mean_mm": c[0],
        "pre3d_calibration_std_mm": c[1],
        "pre3d_validation_mean_mm_lsq": vl[0],
        "pre3d_validation_std_mm_lsq": vl[1],
        "pre3d_calibration_mean_mm_lsq": cl[0],
        "frames_total": cal.total,
        "frames_segmented": cal.segmented,
        "frames_skipped": dict(cal.skipped),
        "validation_frames_total": val.total,
        "validation_frames_segmented": val.segmented,
        "validation_frames_skipped": dict(val.skipped),
        "segmented_frame_indices": cal.indices.tolist(),
        "validation_segmented_frame_indices": val.indices.tolist(),
        "outlier_frames": int(outliers.sum()),
        "labeling": {
            "patterns": "bottom line first" if flip_p else "top line first",
            "wires": "left to right" if flip_w else "right to left",
            "calibration_pre3d_mm": label_scores,
        },
        "wire_names": geometry.wire_names,
        "frames": {"image": names.image, "probe": names.probe},
    }
