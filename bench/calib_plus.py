"""Calibration against PLUS on its own data: our PRE3D / ImageToProbe / lag vs PLUS's, and segmentation speed.

Ratios measured in one run: validation PRE3D ours / PLUS's results file, lag error vs PLUS's TrackerLagSec,
and wire-segmentation time per frame of ours (sheared line filters, row-segment disk, ROI crop) against a
straightforward reference with 2D footprints on the whole frame (same output, checked). Needs
../shared/data/plus; ``--quick`` segments 12 frames for the timing and skips the full calibration.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from mlrecon.calib.fcal import calibrate_spatial, images_mf, relative_transform
from mlrecon.calib.temporal import lag_from_poses, line_position_signal
from mlrecon.calib.wire_segmentation import SegmentationParams, disk, morphological_filter
from mlrecon.io.plus_config import read_config
from mlrecon.io.plus_sequence import read_sequence

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "plus"
PLUS_VALIDATION_MEAN_MM = 0.539932
PLUS_TRACKER_LAG_S = -0.0648266
#: ClipRectangleOrigin/Size of <vtkTemporalCalibrationAlgo> in PlusDeviceSet_fCal_Sim_TemporalCalibration.xml.
TEMPORAL_CLIP = (27, 27, 766, 562)
PLUS_MATRIX = np.array(
    [
        [-0.000519165, 0.0744587, 0.000837223, 11.2137],
        [-0.0803067, -6.68987e-005, 0.00174527, 48.4162],
        [0.00181709, -0.000804192, 0.0773718, -0.398993],
        [0, 0, 0, 1],
    ]
)


def reference_morphology(image: np.ndarray, p: SegmentationParams) -> np.ndarray:
    """PLUS's morphology with generic 2D footprints on the whole frame (the timing baseline)."""
    h, w = image.shape
    x0, y0, x1, y1 = p.roi(w, h)
    mask = np.zeros((h, w), bool)
    mask[y0:y1, x0:x1] = True
    b = p.bar_px
    n = 2 * b + 1
    fps = [
        np.ones((1, n), bool),
        np.fliplr(np.eye(n, dtype=bool)),
        np.ones((n, 1), bool),
        np.eye(n, dtype=bool),
    ]
    work = image.astype(np.int16)
    for fp in fps:
        er = np.where(mask, ndimage.grey_erosion(work, footprint=fp, mode="constant", cval=255), 0)
        di = np.where(mask, ndimage.grey_dilation(er, footprint=fp, mode="constant", cval=0), 0)
        work = np.maximum(work - di, 0)
    d = disk(p.circle_px)
    er = np.where(mask, ndimage.grey_erosion(work, footprint=d, mode="constant", cval=255), 0)
    return np.where(mask, ndimage.grey_dilation(er, footprint=d, mode="constant", cval=0), 0).astype(np.uint8)


def run(options: dict[str, Any]) -> dict[str, Any]:
    if not DATA.is_dir():
        return {"name": "calib_plus", "skipped": f"PLUS data not found at {DATA}"}
    quick = bool(options.get("quick"))
    cfg = read_config(DATA / "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml")
    params = SegmentationParams.from_config(cfg.segmentation)
    cal = read_sequence(DATA / "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha")
    frames = cal.images[:12] if quick else cal.images[:40]
    t0 = time.perf_counter()
    ours = [morphological_filter(f, params) for f in frames]
    t_ours = (time.perf_counter() - t0) / len(frames)
    t0 = time.perf_counter()
    ref = [reference_morphology(f, params) for f in frames]
    t_ref = (time.perf_counter() - t0) / len(frames)
    same = all(np.array_equal(a, b) for a, b in zip(ours, ref, strict=True))
    out: dict[str, Any] = {
        "name": "calib_plus",
        "morphology_ms_per_frame": {"ours": 1e3 * t_ours, "reference_2d": 1e3 * t_ref},
        "morphology_speedup": t_ref / t_ours,
        "morphology_identical": same,
    }
    v = read_sequence(DATA / "WaterTankBottomTranslationVideoBuffer.igs.mha")
    tr = read_sequence(DATA / "WaterTankBottomTranslationTrackerBuffer.igs.mha")
    m, ok = relative_transform(tr, "Probe", "Reference")
    ts = tr.timestamps
    temporal: dict[str, Any] = {"plus_lag_s": PLUS_TRACKER_LAG_S}
    # Whole frame (PLUS's regression test) and the config's <vtkTemporalCalibrationAlgo> rectangle.
    for clip_name, clip in (("whole_frame", None), ("config_clip", TEMPORAL_CLIP)):
        ft, fv = line_position_signal(images_mf(v), v.timestamps, clip)
        for mode, plus, max_lag in (("default", False, 2.0), ("plus_compatible", True, 0.5)):
            lag = lag_from_poses(ft, fv, ts[ok], m[ok, :3, 3], max_lag, 0.001, plus)
            temporal[f"{clip_name}_{mode}"] = {
                "lag_s": lag.lag_s,
                "error_ms": 1e3 * (lag.lag_s - PLUS_TRACKER_LAG_S),
            }
    out["temporal"] = temporal
    if not quick:
        val = read_sequence(DATA / "fCal_Test_Validation_3NWires_fCal2.0.igs.mha")
        t0 = time.perf_counter()
        r = calibrate_spatial(cfg, cal, val)
        dt = time.perf_counter() - t0
        t = np.array(r["image_to_probe"])
        corners = np.array([[27, 27, 0, 1], [793, 27, 0, 1], [27, 589, 0, 1], [793, 589, 0, 1]], float)
        dist = np.linalg.norm((corners @ t.T - corners @ PLUS_MATRIX.T)[:, :3], axis=1)
        out["spatial"] = {
            "pre3d_validation_mean_mm": r["pre3d_validation_mean_mm"],
            "pre3d_validation_mean_mm_lsq": r["pre3d_validation_mean_mm_lsq"],
            "plus_pre3d_validation_mean_mm": PLUS_VALIDATION_MEAN_MM,
            "pre3d_ratio_ours_over_plus": r["pre3d_validation_mean_mm"] / PLUS_VALIDATION_MEAN_MM,  # type: ignore[operator]
            "corner_distance_to_plus_mm": dist.tolist(),
            "frames_segmented": [r["frames_segmented"], r["validation_frames_segmented"]],
            "plus_frames_segmented": [184, 103],
            "seconds": dt,
        }
    return out
