"""Scoring what the benchmarks record against ground truth (pure: numpy only, no bus, no processes)."""
