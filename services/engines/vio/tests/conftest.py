"""Fixtures of the vio tests: one short rendered walk per session (~10 s to render)."""

from __future__ import annotations

from pathlib import Path

import pytest

WALK_SECONDS = 8.0


@pytest.fixture(scope="session")
def rendered_walk(tmp_path_factory) -> Path:
    """An 8 s handheld walk (640x480, 30 FPS, motion blur, sensor and IMU noise) with exact ground truth."""
    from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, synthesize

    root = tmp_path_factory.mktemp("vio") / "walk"
    synthesize(SynthConfig(devices=(DeviceSpec(trajectory="walk", seconds=WALK_SECONDS, seed=0),)), root)
    return root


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
