"""The live ORB-SLAM3 engine on real ORB-SLAM3 (each run in a spawned process: one system per process)."""

from __future__ import annotations

import logging

import numpy as np
import pyorbslam3  # noqa: F401  (the ORB-SLAM3 bindings are a test requirement: fail loudly if missing)
import pytest

from arcoord.engines.orbslam3.offline import live_engine_outputs, run_isolated

log = logging.getLogger(__name__)


@pytest.mark.slow
@pytest.mark.parametrize("inertial", [False, True], ids=["mono", "mono_inertial"])
def test_the_near_static_euroc_start_is_reported_as_initialising(euroc_excerpt, orb_vocabulary, inertial):
    """The real EuRoC V1_01 drone barely moves in its first 5 s: no parallax to initialise a monocular map."""
    run = run_isolated(live_engine_outputs, str(euroc_excerpt / "mav0"), str(orb_vocabulary), inertial)
    valid, states = run["valid"].astype(bool), run["state"]
    log.info("EuRoC static start, inertial=%s: %d/%d frames with a pose, states %s, %.0f ms per frame (p50)",
             inertial, valid.sum(), len(valid), {s: int((states == s).sum()) for s in set(states.tolist())},
             1e3 * np.median(run["track_s"]))  # fmt: skip
    assert not run["metric"].any()
    # Measured: ORB-SLAM3 never finds the parallax to initialise here (mono and mono-inertial alike), and the
    # engine says so on every frame instead of giving a pose of a degenerate map.
    assert all(s == "INITIALIZING" for s in states) and not valid.any()
    assert all(T is None or np.isnan(T).all() for T in run["T"])
