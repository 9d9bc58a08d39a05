"""Tell a colour frame that carries no picture (all black, all white, one flat colour) from a real one."""

from __future__ import annotations

import numpy as np


def blank_color(rgb: np.ndarray, min_spread: float = 8.0, stride: int = 4) -> bool:
    """Whether a colour frame is blank: its brightness spread is under ``min_spread`` grey levels.

    A dropped-out or covered camera, an exposure failure or a driver fault gives frames of one flat
    colour; segmenting or tracking on them learns nonsense (a background model of black, a mask of the
    whole image). The spread is the 99th minus the 1st percentile of the mean of the three channels over
    every ``stride``-th pixel, robust to a few hot pixels and to sensor noise.

    Parameters
    ----------
    rgb : ndarray
        (H, W, 3) uint8 colour frame.
    min_spread : float
        Smallest brightness spread of a real picture, grey levels (0-255).
    stride : int
        Pixel step of the subsample.

    Returns
    -------
    bool
    """
    a = np.asarray(rgb)
    if a.size == 0:
        return True
    grey = a[::stride, ::stride].astype(np.float32)
    if grey.ndim == 3:
        grey = grey.mean(axis=-1)
    lo, hi = np.percentile(grey, [1.0, 99.0])
    return bool(hi - lo < min_spread)
