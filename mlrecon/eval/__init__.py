"""Metrics: pose accuracy (paper's APE/ARE/MD/MRE/FDR/ADR/TD) and reconstruction quality."""
