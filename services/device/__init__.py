"""The device side: SDK, simulator and synthetic dataset generation."""
