"""Fixtures of the decoder tests: a recorded H.264 stream of a camera panning over a photo, with IMU."""

from __future__ import annotations

import pytest

from arcoord.decoder.testing import Stream, panning_frames, record_stream


@pytest.fixture(scope="session")
def stream() -> Stream:
    """40 frames at 30 Hz (IDRs at 0, 10, 20, 30) with 200 Hz IMU from 30 ms before the first frame."""
    return record_stream(panning_frames(40), keyint=10)
