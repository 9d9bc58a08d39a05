"""Rigid-body geometry: SE(3), rotations, the continuous 6D rotation representation."""
