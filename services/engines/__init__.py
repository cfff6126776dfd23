"""SLAM engines: one contract, one image per engine."""
