"""Compounding posed B-mode frames into volumes: bin filling, interpolation, hole filling."""
