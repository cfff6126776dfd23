"""Fixtures of the end-to-end tests: a rendered walk shared by every test that streams one."""

from __future__ import annotations

import pytest

from arcoord.common.datasets.euroc import read_euroc


@pytest.fixture(scope="session")
def walk(render_walk):
    """A rendered 9 s handheld walk (640x480 at 30 FPS, 200 Hz IMU, no motion blur)."""
    return read_euroc(render_walk(9.0, seed=5))
