"""The simulator: RGB-D camera, probe, hand, phantoms, B-mode images, trajectories, faults, with ground truth."""
