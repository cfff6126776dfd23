"""Fixtures every test folder shares: the read-only real data beside the repository, a Zenoh router.

The real data lives in ``../shared/data`` (or ``$ARCOORD_SHARED_DATA``); it is never copied into
the project. A test that needs it skips with a message saying where it looked.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest


def shared_data_path() -> Path:
    env = os.environ.get("ARCOORD_SHARED_DATA")
    return Path(env).resolve() if env else (Path(__file__).resolve().parent / ".." / "shared" / "data").resolve()


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    """The shared real-data folder; skips when absent."""
    path = shared_data_path()
    if not path.is_dir():
        pytest.skip(f"shared real data not found at {path} (set ARCOORD_SHARED_DATA to its folder)")
    return path


@pytest.fixture(scope="session")
def trajectory_path(shared_data_dir: Path) -> Callable[[str], Path]:
    """Path of a named real TUM trajectory of shared_data_dir/trajectories; skips when it is missing."""

    def find(name: str) -> Path:
        path = shared_data_dir / "trajectories" / name
        if not path.is_file():
            pytest.skip(f"real trajectory {path} not found")
        return path

    return find


@pytest.fixture(scope="session")
def shared_trajectory_files(shared_data_dir: Path) -> list[Path]:
    """Every TUM ground-truth file of shared_data_dir/trajectories."""
    files = sorted((shared_data_dir / "trajectories").glob("*.txt"))
    if not files:
        pytest.skip(f"no trajectory files in {shared_data_dir / 'trajectories'}")
    return files


@pytest.fixture(scope="session")
def euroc_excerpt(shared_data_dir: Path) -> Path:
    """The real EuRoC V1_01 excerpt (95 frames, the whole IMU, 20 Hz ground truth)."""
    path = shared_data_dir / "euroc_v1_01_first5s"
    if not (path / "mav0").is_dir():
        pytest.skip(f"real EuRoC excerpt not found at {path}")
    return path


@pytest.fixture
def zenoh_router():
    """A real Zenoh router on a free loopback port (multicast scouting off); yields its endpoint."""
    from arcoord.common.bus import open_router
    from arcoord.common.net import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router(endpoint):
        yield endpoint


@pytest.fixture
def bus_client(zenoh_router):
    """``BusSettings`` of a client of ``zenoh_router``."""
    from arcoord.common.bus import client_settings

    return client_settings(zenoh_router)


@pytest.fixture(scope="session")
def render_walk(tmp_path_factory):
    """Factory: ``render_walk(seconds, seed, blur=False)`` -> the folder of a rendered handheld walk (640x480
    at 30 FPS, 200 Hz IMU, exact ground truth, EuRoC layout); each one rendered once per session (~25 frames/s).
    ``blur=True`` renders the default photometry (motion blur, auto-exposure, sensor noise)."""
    from arcoord.device.synth.photometric import Photometry
    from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, synthesize

    rendered: dict[tuple, Path] = {}

    def render(seconds: float, seed: int, blur: bool = False) -> Path:
        key = (float(seconds), int(seed), bool(blur))
        if key not in rendered:
            root = tmp_path_factory.mktemp(f"walk{seconds:g}s-seed{seed}{'-blur' if blur else ''}")
            photometry = Photometry() if blur else Photometry(motion_blur=False)
            synthesize(SynthConfig(devices=(DeviceSpec(trajectory="walk", seconds=seconds, seed=seed),),
                                   photometry=photometry), root)  # fmt: skip
            rendered[key] = root
        return rendered[key]

    return render


@pytest.fixture(scope="session")
def orb_vocabulary(tmp_path_factory) -> Path:
    """An ORB vocabulary for ORB-SLAM3, trained on rendered views once per test session (~25 s)."""
    from rich.console import Console

    from arcoord.cli.vocab import ensure_vocabulary

    path = tmp_path_factory.mktemp("vocabulary") / "orb_vocabulary.txt"
    ensure_vocabulary(path, Console(quiet=True))
    return path


# A real gateway on a loopback bus, for the tests of the gateway and of what talks to it (SDK, simulator).


@pytest.fixture(scope="module")
def bus_endpoint():
    """A Zenoh router on a free loopback port, for one test module."""
    from arcoord.gateway import testing

    with testing.loopback_bus() as endpoint:
        yield endpoint


@pytest.fixture(scope="module")
def gateway_bus(bus_endpoint):
    """The gateway's own bus session."""
    from arcoord.gateway import testing

    with testing.bus_client(bus_endpoint) as session:
        yield session


@pytest.fixture(scope="module")
def probe_bus(bus_endpoint):
    """A second client session: what another service on the bus sees and publishes."""
    from arcoord.gateway import testing

    with testing.bus_client(bus_endpoint) as session:
        yield session


@pytest.fixture(scope="module")
def gateway(gateway_bus, bus_endpoint):
    """A running gateway (ephemeral UDP and HTTP ports) on ``gateway_bus``."""
    from arcoord.gateway import testing

    with testing.running_gateway(gateway_bus, bus_endpoint) as runner:
        yield runner


@pytest.fixture(scope="module")
def router_endpoint() -> Iterator[str]:
    """A Zenoh router of this test process on a free loopback port (what the tests' child processes connect to)."""
    from arcoord.common.bus import open_router
    from arcoord.common.net import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router(endpoint):
        yield endpoint
