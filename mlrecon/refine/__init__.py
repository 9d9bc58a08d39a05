"""Pose refinement: the dual-stage Pose Refiner and classical baselines."""
