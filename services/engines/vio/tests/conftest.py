"""Fixtures of the vio tests: the engine's run over the shared rendered walk, once per session."""

from __future__ import annotations

import pytest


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
