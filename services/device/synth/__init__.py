"""Synthetic camera + IMU sequences with exact ground truth, rendered from real or parametric motion."""
