"""Fixtures of the vio tests: a short rendered walk and the engine's run over it, once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

WALK_SECONDS = 8.0


@pytest.fixture(scope="session")
def rendered_walk(render_walk) -> Path:
    """An 8 s handheld walk (640x480, 30 FPS, motion blur, sensor and IMU noise) with exact ground truth."""
    return render_walk(WALK_SECONDS, seed=0, blur=True)


@pytest.fixture(scope="session")
def walk_run(rendered_walk):
    """The vio engine's offline run over the rendered walk: (sequence, OfflineRun)."""
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.engines.offline import run_offline
    from arcoord.engines.vio.engine import VioEngine

    sequence = read_euroc(rendered_walk)
    engine = VioEngine("vio", DeviceCalibration.of_sequence(sequence))
    return sequence, run_offline(engine, sequence)
