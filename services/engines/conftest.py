"""Fixtures the engines' tests share: one rendered walk for every engine to be measured on."""

from __future__ import annotations

from pathlib import Path

import pytest

WALK_SECONDS = 8.0


@pytest.fixture(scope="session")
def rendered_walk(render_walk) -> Path:
    """An 8 s handheld walk (640x480, 30 FPS, motion blur, sensor and IMU noise) with exact ground truth."""
    return render_walk(WALK_SECONDS, seed=0, blur=True)
