"""Fixtures of the orchestrator's tests: a real Zenoh router, settings, a served API over the local
backend (real child processes), a registration body, process checks, and an ORB vocabulary."""

from __future__ import annotations

import secrets
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import psutil
import pytest

from arcoord.orchestrator.backends import Backend, create_backend
from arcoord.orchestrator.service import OrchestratorRunner
from arcoord.orchestrator.settings import OrchestratorSettings
from arcoord.orchestrator.testing import pid_alive

TOKEN_SECRET = secrets.token_hex(32)


@pytest.fixture
def token_secret() -> str:
    return TOKEN_SECRET


@pytest.fixture
def make_settings(router_endpoint: str, tmp_path: Path) -> Callable[..., OrchestratorSettings]:
    """``OrchestratorSettings`` for tests: ephemeral API port, the test router, logs under tmp_path."""

    def make(**overrides) -> OrchestratorSettings:
        values = dict(
            api_port=0,
            token_secret=TOKEN_SECRET,
            bus={"mode": "client", "connect": router_endpoint},
            run_dir=tmp_path / "run",
            start_timeout_s=45.0,
            stop_grace_s=3.0,
            gateway_udp_port=17600,
            gateway_ws_url="ws://127.0.0.1:17601/v1/ws",
        )
        values.update(overrides)
        return OrchestratorSettings(**values)

    return make



def children_of_this_process() -> list[psutil.Process]:
    return [p for p in psutil.Process().children(recursive=True) if p.is_running()]


class Api:
    """A served orchestrator (real uvicorn on an ephemeral port) and an httpx client of it."""

    def __init__(self, runner: OrchestratorRunner, admin_token: str = ""):
        self.runner = runner
        headers = {"Authorization": f"Bearer {admin_token}"} if admin_token else {}
        self.http = httpx.Client(base_url=runner.url, headers=headers, timeout=90.0)

    def close(self) -> None:
        self.http.close()
        self.runner.stop()


@pytest.fixture
def serve(make_settings) -> Iterator[Callable[..., Api]]:
    """Start an orchestrator API with ``make_settings(**overrides)``; stopped (with its devices) after the
    test, which fails if any child process of the test is then still running."""
    before = {p.pid for p in children_of_this_process()}
    started: list[Api] = []

    def start(**overrides) -> Api:
        settings = make_settings(**overrides)
        api = Api(OrchestratorRunner(settings).start(), settings.admin_token)
        started.append(api)
        return api

    yield start
    for api in started:
        api.close()
    assert_no_children_left(before)


@pytest.fixture
def api(serve) -> Api:
    return serve()


@pytest.fixture
def backend_of(make_settings) -> Iterator[Callable[..., Backend]]:
    """A backend made from ``make_settings(**overrides)``; closed after the test (no child left)."""
    before = {p.pid for p in children_of_this_process()}
    backends: list[Backend] = []

    def make(**overrides) -> Backend:
        backends.append(create_backend(make_settings(**overrides)))
        return backends[-1]

    yield make
    for backend in backends:
        backend.close()
    assert_no_children_left(before)


def calibration_dict(width: int = 640, height: int = 480) -> dict:
    """A pinhole camera + IMU calibration as the registration body carries it."""
    return {
        "camera": {
            "width": width, "height": height, "fu": 458.0, "fv": 457.0, "cu": width / 2, "cv": height / 2,
            "distortion_model": "radial-tangential", "distortion_coefficients": [0.0, 0.0, 0.0, 0.0],
            "T_body_cam": [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0], "rate_hz": 30.0,
        },
        "imu": {"rate_hz": 200.0},
    }  # fmt: skip


@pytest.fixture
def calibration() -> dict:
    return calibration_dict()


@pytest.fixture
def registration() -> Callable[..., dict]:
    """A valid ``POST /v1/devices`` body; keyword arguments replace fields."""

    def make(device: str = "phone1", space: str = "lab", engines: str | None = "none", **fields) -> dict:
        body = {
            "space": space,
            "device": device,
            "calibration": calibration_dict(),
            "video": {"width": 640, "height": 480, "rate_hz": 30.0, "codec": "h264"},
        }
        if engines is not None:
            body["engines"] = engines
        body.update(fields)
        return body

    return make


@pytest.fixture
def alive() -> Callable[[int], bool]:
    """Whether a pid is a running (not zombie) process."""
    return pid_alive


def assert_no_children_left(before: set[int]) -> None:
    left = [p for p in children_of_this_process() if p.pid not in before and pid_alive(p.pid)]
    for p in left:
        p.kill()
    assert not left, f"child processes left running: {[(p.pid, p.cmdline()) for p in left]}"


@pytest.fixture
def no_children_left() -> Iterator[None]:
    """Fail the test if it leaves a child process of this test process running (request it first)."""
    before = {p.pid for p in children_of_this_process()}
    yield
    assert_no_children_left(before)
