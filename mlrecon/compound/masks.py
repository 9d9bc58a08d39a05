"""Which pixels of a frame are pasted: clip rectangle and fan (sector) masks, PLUS's rules.

Both masks are (H, W) bool arrays, true for pixels to paste, computed once per reconstruction (they do not
depend on the pose). Rules follow ``vtkPlusPasteSliceIntoVolume``'s optimized insertion with image spacing 1
(pixel units):

* Clip rectangle (origin ``(x0, y0)``, size ``(w, h)``): columns ``ceil(x0) .. floor(x0 + w)`` and rows
  ``ceil(y0) .. floor(y0 + h)``, clamped to the image: PLUS includes the pixel at ``x0 + w`` (one more
  than the size suggests) unless the image ends first.
* Fan: per row at depth ``y = v - fy`` below the fan origin ``(fx, fy)``, columns from
  ``ceil(tan(left) * y + fx + 1)`` to ``floor(tan(right) * y + fx - 1)``, inside the stop radius
  (``x^2 + y^2 <= r_stop^2`` with the same +-1 pixel margins) and outside the start radius. The fan
  applies only when one of the two angles is non-zero.
"""

from __future__ import annotations

import math

import numpy as np


def clip_mask(
    width: int,
    height: int,
    clip_origin: tuple[float, float] | None = None,
    clip_size: tuple[float, float] | None = None,
) -> np.ndarray:
    """(H, W) bool mask of the clip rectangle; all true when no rectangle (or a non-positive size) is
    given."""
    m = np.zeros((height, width), bool)
    if clip_origin is None or clip_size is None or clip_size[0] <= 0 or clip_size[1] <= 0:
        m[:] = True
        return m
    x0 = math.ceil(clip_origin[0])
    x1 = math.floor(clip_origin[0] + clip_size[0])
    y0 = math.ceil(clip_origin[1])
    y1 = math.floor(clip_origin[1] + clip_size[1])
    x0, x1 = sorted((x0, x1))
    y0, y1 = sorted((y0, y1))
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, width - 1), min(y1, height - 1)
    if x0 <= x1 and y0 <= y1:
        m[y0 : y1 + 1, x0 : x1 + 1] = True
    return m


def fan_mask(
    width: int,
    height: int,
    angles_deg: tuple[float, float],
    origin_px: tuple[float, float],
    radius_start_px: float = 0.0,
    radius_stop_px: float = 500.0,
    pixel_aspect: float = 1.0,
) -> np.ndarray:
    """(H, W) bool mask of a curvilinear fan (sector); all true when both angles are zero.

    Parameters
    ----------
    angles_deg : (float, float)
        Left and right fan edge angles from the image's v axis, degrees (either order).
    origin_px : (float, float)
        Fan apex (u, v), pixels.
    radius_start_px, radius_stop_px : float
        Inner and outer radius, pixels (PLUS's default stop radius is 500).
    pixel_aspect : float
        Row spacing over column spacing (1 for square pixels).
    """
    if angles_deg[0] == 0 and angles_deg[1] == 0:
        return np.ones((height, width), bool)
    tl = math.tan(math.radians(angles_deg[0])) * abs(pixel_aspect)
    tr = math.tan(math.radians(angles_deg[1])) * abs(pixel_aspect)
    if tl > tr:
        tl, tr = tr, tl
    fx, fy = float(origin_px[0]), float(origin_px[1])
    v = np.arange(height, dtype=float)
    y = v - fy
    start = np.ceil(tl * y + fx + 1.0)
    end = np.floor(tr * y + fx - 1.0)
    sq_depth = (y * y) * pixel_aspect**2
    d_stop = radius_stop_px**2 - sq_depth
    inside = d_stop >= 0
    dx_stop = np.sqrt(np.where(inside, d_stop, 0.0))
    start = np.maximum(start, np.ceil(fx - dx_stop + 1.0))
    end = np.minimum(end, np.floor(fx + dx_stop - 1.0))
    d_start = radius_start_px**2 - sq_depth
    has_mid = inside & (d_start > 0)
    dx_start = np.sqrt(np.where(has_mid, d_start, 0.0))
    mid_s = np.ceil(fx - dx_start + 1.0)
    mid_e = np.floor(fx + dx_start - 1.0)
    u = np.arange(width, dtype=float)[None, :]
    m = (u >= start[:, None]) & (u <= end[:, None]) & inside[:, None]
    m &= ~(has_mid[:, None] & (u >= mid_s[:, None]) & (u <= mid_e[:, None]))
    return m
