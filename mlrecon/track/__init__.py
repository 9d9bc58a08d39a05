"""Markerless probe tracking: reference segmentation, ICG tracking, divergence detection, global re-init."""
