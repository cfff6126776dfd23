"""Fixtures of the global map's tests: a synthetic room of landmarks and a vocabulary trained on its descriptors."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.vocabulary import train_vocabulary
from arcoord.globalmap.testing import room_world


@pytest.fixture(scope="session")
def world():
    return room_world(seed=0)


@pytest.fixture(scope="session")
def world_vocabulary(world):
    """A small vocabulary of the room's descriptors (k 10, depth 4), as `arcoord vocab build` would train one."""
    return train_vocabulary(world.descriptors, np.arange(len(world.descriptors)) // 50, k=10, depth=4, seed=0)


@pytest.fixture(scope="session")
def world_vocabulary_path(world_vocabulary, tmp_path_factory):
    return world_vocabulary.write_text(tmp_path_factory.mktemp("vocabulary") / "room_voc.txt")
