"""The simulator: RGB-D camera, probe, hand, phantoms, B-mode, trajectories and faults, with ground truth."""
