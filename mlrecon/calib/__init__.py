"""Spatial (N-wire) and temporal calibration."""
