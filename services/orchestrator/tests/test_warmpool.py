"""The local backend's warm pool (``warm_pool``): idle processes of the default pipeline, started ahead, assigned a
device's services over gRPC when it starts; cold starts where the pool has none or an assignment fails, cold
restarts, refills, clean-up. Real parts: the backend's child processes, a Zenoh router on loopback, gRPC control
(mutual TLS with a bus CA in the TLS case), the backend's records store."""

from __future__ import annotations

import os
import secrets
import signal
import socket
import ssl
import subprocess
import sys
import textwrap
import time

import psutil
import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from arcoord.common import busacl
from arcoord.common.bus import client_settings, open_router
from arcoord.common.buspki import BusCA, common_name_of
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.control import POOL_SERVICE, stats, wait_healthy
from arcoord.common.net import free_port
from arcoord.common.telemetry import metric_values
from arcoord.orchestrator.backends import DeviceSpec, VideoSpec, local, warmpool
from arcoord.orchestrator.backends.base import ServiceState
from arcoord.orchestrator.backends.localrecords import STORE_FILE, LocalRecords
from arcoord.orchestrator.settings import OrchestratorSettings
from arcoord.orchestrator.testing import wait_for

pytestmark = pytest.mark.slow

WARM_S = 90.0  # one idle process at a time: a decoder, then a selector (torch), on two busy cores


def spec_of(calibration: dict, device: str = "phone1", preset: str = "none") -> DeviceSpec:
    return DeviceSpec("lab", device, DeviceCalibration.from_dict(calibration), VideoSpec(640, 480, 30.0), preset)


def records_of(data_dir) -> list[tuple[str, dict]]:
    """What the backend on ``data_dir`` has recorded (a reader of its store of its own)."""
    records = LocalRecords(data_dir / STORE_FILE)
    try:
        return records.load()
    finally:
        records.close()


def idle_pids(data_dir) -> dict[str, int]:
    """Service name -> pid of the idle pooled processes recorded on ``data_dir`` (one of each: ``warm_pool=1``)."""
    pids = {record["name"]: record["pid"] for kind, record in records_of(data_dir) if kind == "pool"}
    assert len(pids) == len([1 for kind, _ in records_of(data_dir) if kind == "pool"]), "one idle per service"
    return pids


def recorded_env(data_dir, device: str) -> dict[str, dict[str, str]]:
    """Service name -> the environment recorded for the service of lab/``device`` (what a restart uses)."""
    for kind, record in records_of(data_dir):
        if kind == "device" and record["spec"]["device"] == device:
            return {s["name"]: s["env"] for s in record["services"]}
    raise AssertionError(f"no record of device {device}")


def environ(pid: int) -> dict[str, str]:
    return psutil.Process(pid).environ()


def metric(name: str, **labels: str) -> float:
    text = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    return metric_values().get(f"{name}{{{text}}}", 0.0)


def taken(service: str, outcome: str) -> float:
    return metric("arcoord_orchestrator_pool_taken_total", service=service, outcome=outcome)


def warm(backend, timeout_s: float = WARM_S) -> dict[str, int]:
    """Wait until the pool is full and warm; its idle pids."""
    assert backend.pool.wait_warm(timeout_s), f"pool not warm: {backend.pool.counts()}"
    return idle_pids(backend.data_dir)


def pipeline_of(pool) -> list[str]:
    """The pooled services of a device's pipeline (the pool may hold a space's global map beside them)."""
    return [name for name in pool.services if name != "globalmap"]


def kill_group(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def test_a_device_takes_its_services_from_the_pool_which_refills(backend_of, calibration, monkeypatch, alive):
    """The pool warms one idle decoder and selector ("none"); a device of the vio preset gets those very processes
    (hits), its vio engine cold (a miss: not pooled); all serve and report the device in Stats; the recorded env is
    the cold one on the pooled ports; the pool refills after the pause; a pooled service killed with SIGKILL is
    started again cold on its port; close() stops every idle process and the device."""
    monkeypatch.setattr(warmpool, "REFILL_PAUSE_S", 0.5)
    backend = backend_of(warm_pool=1, default_engines="none")
    assert pipeline_of(backend.pool) == ["decoder", "selector"]
    idle = warm(backend)
    assert set(idle) == set(backend.pool.services)
    assert backend.pool.counts() == {name: {"warm": 1, "warming": 0} for name in backend.pool.services}
    assert metric("arcoord_orchestrator_pool_idle", service="decoder") == 1
    for pid in idle.values():
        env = environ(pid)
        assert env["ARCOORD_POOL"] == "1" and "ARCOORD_SPACE" not in env and "ARCOORD_DEVICE" not in env
    before = {(s, o): taken(s, o) for s in ("decoder", "selector", "engine:vio") for o in ("hit", "miss")}

    handle = backend.start_device(spec_of(calibration, preset="vio"))
    services = {s.name: s for s in handle.services}
    assert list(services) == ["decoder", "engine:vio", "selector"]
    assert services["decoder"].pid == idle["decoder"] and services["selector"].pid == idle["selector"]
    engine = services["engine:vio"]
    assert engine.pid not in idle.values() and "ARCOORD_POOL" not in environ(engine.pid)  # started cold
    assert taken("decoder", "hit") == before["decoder", "hit"] + 1
    assert taken("selector", "hit") == before["selector", "hit"] + 1
    assert taken("engine:vio", "miss") == before["engine:vio", "miss"] + 1
    for service in services.values():
        assert service.state is ServiceState.SERVING
        wait_healthy(service.grpc, timeout_s=5)
        reply = stats(service.grpc)
        assert (reply.service, reply.space, reply.device) == (service.name, "lab", "phone1")

    recorded = recorded_env(backend.data_dir, "phone1")
    for name in ("decoder", "selector"):
        env, started_with = recorded[name], environ(services[name].pid)
        assert started_with["ARCOORD_POOL"] == "1" and "ARCOORD_POOL" not in env  # started idle, recorded cold
        assert env["ARCOORD_SPACE"] == "lab" and env["ARCOORD_DEVICE"] == "phone1" and "ARCOORD_CALIBRATION" in env
        assert services[name].grpc == f"127.0.0.1:{env['ARCOORD_GRPC_PORT']}"
        assert env["ARCOORD_GRPC_PORT"] == started_with["ARCOORD_GRPC_PORT"]  # the ports it was started idle on
        assert env["ARCOORD_METRICS_PORT"] == started_with["ARCOORD_METRICS_PORT"] == str(services[name].metrics_port)
    assert recorded["decoder"]["ARCOORD_WIDTH"] == "640" and recorded["selector"]["ARCOORD_ENGINES"] == "vio"
    # the variables of a cold start: those of the engine started cold, but for each service's own
    cold = set(recorded["engine:vio"]) - {"ARCOORD_ENGINE"}
    assert set(recorded["decoder"]) - {"ARCOORD_WIDTH", "ARCOORD_HEIGHT"} == cold
    assert set(recorded["selector"]) - {"ARCOORD_ENGINES", "ARCOORD_SELECTOR_MODEL"} == cold

    refilled = warm(backend)  # the pause was short: a new decoder and selector, idle
    assert set(refilled) == set(idle) and refilled["decoder"] != idle["decoder"]
    assert refilled["selector"] != idle["selector"]
    assert all(alive(s.pid) for s in services.values())

    decoder = services["decoder"]
    os.kill(decoder.pid, signal.SIGKILL)

    def decoder_again():
        again = backend.status(handle.id).service("decoder")
        return again if again.state is ServiceState.SERVING and again.restarts == 1 else None

    again = wait_for(decoder_again, 45, "the decoder started again")
    assert again.pid != decoder.pid and again.grpc == decoder.grpc and again.pid not in refilled.values()
    env = {k: v for k, v in environ(again.pid).items() if k.startswith("ARCOORD_")}
    assert env == {**recorded["decoder"], "ARCOORD_GENERATION": "1"}  # exactly the recorded cold env
    assert env == recorded_env(backend.data_dir, "phone1")["decoder"]
    assert decoder.grpc == f"127.0.0.1:{env['ARCOORD_GRPC_PORT']}"
    wait_healthy(again.grpc, timeout_s=5)
    assert stats(again.grpc).device == "phone1"

    device_pids = [again.pid, engine.pid, services["selector"].pid]
    backend.close()
    assert not any(alive(pid) for pid in [*refilled.values(), *device_pids])
    assert not [kind for kind, _ in records_of(backend.data_dir) if kind == "pool"]


def test_a_failed_assignment_stops_that_idle_process_and_starts_the_service_cold(
    backend_of, calibration, router_endpoint, monkeypatch, alive, caplog
):  # fmt: skip
    """An idle decoder that refuses its assignment (already assigned elsewhere) and an idle selector that does not
    answer (SIGSTOPped: the call times out) are stopped, and the device's decoder and selector start cold and
    serve; no refill comes within the pause after a take."""
    from arcoord.common.control import assign

    monkeypatch.setattr(local, "ASSIGN_TIMEOUT_S", 1.0)
    monkeypatch.setattr(warmpool, "REFILL_PAUSE_S", 120.0)
    backend = backend_of(warm_pool=1, default_engines="none")
    idle = warm(backend)
    intruder = {"ARCOORD_SPACE": "lab", "ARCOORD_DEVICE": "intruder", "ARCOORD_BUS__MODE": "client",
                "ARCOORD_BUS__CONNECT": router_endpoint}  # fmt: skip
    decoder_grpc = f"127.0.0.1:{environ(idle['decoder'])['ARCOORD_GRPC_PORT']}"
    assert assign(decoder_grpc, intruder).assigned  # no longer idle, though the pool still counts it warm
    wait_healthy(decoder_grpc, timeout_s=30)
    os.killpg(idle["selector"], signal.SIGSTOP)
    before = {(s, o): taken(s, o) for s in ("decoder", "selector") for o in ("hit", "refused")}
    try:
        with caplog.at_level("WARNING", logger="arcoord.orchestrator.backends.local"):
            handle = backend.start_device(spec_of(calibration))
    finally:
        if alive(idle["selector"]):
            os.killpg(idle["selector"], signal.SIGCONT)
    services = {s.name: s for s in handle.services}
    for name in ("decoder", "selector"):  # counted as refused, not as hits
        assert taken(name, "refused") == before[name, "refused"] + 1 and taken(name, "hit") == before[name, "hit"]
    for name, service in services.items():
        assert service.pid != idle[name] and not alive(idle[name]), name
        assert "ARCOORD_POOL" not in environ(service.pid)
        assert service.log_path == str(backend.run_dir / "lab" / "phone1" / f"{name}.log")  # a cold start's log
        wait_healthy(service.grpc, timeout_s=5)
        assert stats(service.grpc).device == "phone1"
    assert services["decoder"].grpc != decoder_grpc
    assert backend.status(handle.id).state == "running"
    assert "pooled decoder" in caplog.text and "is not idle" in caplog.text
    assert "pooled selector" in caplog.text and "DEADLINE_EXCEEDED" in caplog.text
    time.sleep(1.0)
    counts = backend.pool.counts()
    assert counts["decoder"] == counts["selector"] == {"warm": 0, "warming": 0}, counts
    assert metric("arcoord_orchestrator_pool_idle", service="decoder") == 0
    assert metric("arcoord_orchestrator_pool_idle", service="selector") == 0


def test_a_pooled_engine_serves_the_device(backend_of, calibration):
    """With default_engines "vio" the pool holds a vio engine too, idle with its preset only, and a vio device
    gets all three services from the pool."""
    backend = backend_of(warm_pool=1, default_engines="vio")
    assert pipeline_of(backend.pool) == ["decoder", "engine:vio", "selector"]
    idle = warm(backend)
    engine_env = environ(idle["engine:vio"])
    assert engine_env["ARCOORD_ENGINE"] == "vio" and "ARCOORD_CALIBRATION" not in engine_env
    handle = backend.start_device(spec_of(calibration, device="phone2", preset="vio"))
    services = {s.name: s.pid for s in handle.services}
    assert services == {name: idle[name] for name in ("decoder", "engine:vio", "selector")}
    engine = handle.service("engine:vio")
    wait_healthy(engine.grpc, timeout_s=5)
    reply = stats(engine.grpc)
    assert (reply.service, reply.space, reply.device) == ("engine:vio", "lab", "phone2")
    assert "ARCOORD_CALIBRATION" in recorded_env(backend.data_dir, "phone2")["engine:vio"]


def test_a_successor_stops_the_idle_processes_a_crashed_predecessor_left(
    backend_of, router_endpoint, tmp_path, alive
):  # fmt: skip
    """A backend SIGKILLed with its pool warm leaves its idle processes running (their lease is fresh); the next
    backend on the same data_dir stops them and forgets their records, and takes none over as a device."""
    run_dir = tmp_path / "run"
    script = textwrap.dedent(
        f"""
        import time
        from arcoord.orchestrator.backends import create_backend
        from arcoord.orchestrator.settings import OrchestratorSettings

        settings = OrchestratorSettings(
            token_secret={secrets.token_hex(32)!r}, bus={{"mode": "client", "connect": {router_endpoint!r}}},
            run_dir={str(run_dir)!r}, warm_pool=1, default_engines="none", stop_grace_s=3.0,
        )
        backend = create_backend(settings)
        print("warm" if backend.pool.wait_warm({WARM_S}) else "cold", flush=True)
        time.sleep(120)
        """
    )
    predecessor = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    left: dict[str, int] = {}
    try:
        assert predecessor.stdout.readline().strip() == "warm"
        left = idle_pids(run_dir / local.DEFAULT_DATA_DIR)
        assert {"decoder", "selector"} <= set(left)
        predecessor.send_signal(signal.SIGKILL)  # no clean-up at all
        predecessor.wait()
        time.sleep(1.5)  # beyond a parent-death signal's reach: they live by their lease
        assert all(alive(pid) for pid in left.values())

        successor = backend_of()  # same run_dir, hence data_dir; no pool of its own
        assert not any(alive(pid) for pid in left.values())
        assert not [kind for kind, _ in records_of(successor.data_dir) if kind == "pool"]
        assert successor.list() == [] and successor.pool is None
    finally:
        if predecessor.poll() is None:
            predecessor.kill()
            predecessor.wait()
        for pid in left.values():
            kill_group(pid)


def presented_common_name(address: str, identity) -> str:
    """The common name of the certificate a mutual-TLS gRPC server at ``address`` presents to ``identity``."""
    host, port = address.rsplit(":", 1)
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    context.load_verify_locations(str(identity.ca))
    context.load_cert_chain(str(identity.cert), str(identity.key))
    context.set_alpn_protocols(["h2"])
    with socket.create_connection((host, int(port)), timeout=5) as raw, context.wrap_socket(
        raw, server_hostname=host
    ) as tls:  # fmt: skip
        der = tls.getpeercert(binary_form=True)
    return x509.load_der_x509_certificate(der).subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def test_on_a_tls_bus_an_idle_process_presents_the_pool_certificate(backend_of, calibration, tmp_path):
    """With bus_pki_dir: an idle process's certificate is the pool's (its control server presents it), it is
    assigned over mutual TLS by the orchestrator's certificate, and the recorded bus certificate of each assigned
    service is its role's."""
    ca, folder = BusCA.create(), tmp_path / "pki"
    ca.save(folder / "ca")
    router = ca.issue(folder, busacl.SHARED_ROUTER)
    orchestrator = ca.issue(folder, busacl.ORCHESTRATOR)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tls = client_settings(endpoint, **orchestrator.bus_fields())
    with open_router(endpoint, **router.bus_fields()):
        backend = backend_of(warm_pool=1, default_engines="none", bus_pki_dir=folder / "ca",
                             bus={"mode": "client", "connect": endpoint, **orchestrator.bus_fields()})  # fmt: skip
        idle = warm(backend)
        for name, pid in idle.items():
            env = environ(pid)
            assert common_name_of(env["ARCOORD_BUS__TLS_CERT"]) == busacl.POOL == "pool", name
            address = f"127.0.0.1:{env['ARCOORD_GRPC_PORT']}"
            assert presented_common_name(address, orchestrator) == "pool"
            wait_healthy(address, timeout_s=5, service=POOL_SERVICE, tls=tls)

        handle = backend.start_device(spec_of(calibration))
        recorded = recorded_env(backend.data_dir, "phone1")
        for service in handle.services:
            assert service.pid == idle[service.name]
            wait_healthy(service.grpc, timeout_s=5, tls=tls)
            assert stats(service.grpc, tls=tls).device == "phone1"
            cert = recorded[service.name]["ARCOORD_BUS__TLS_CERT"]
            assert common_name_of(cert) == f"{service.name}.lab.phone1"
        backend.close()


def test_the_pool_of_a_preset_needing_a_vocabulary_it_lacks_leaves_that_engine_out(backend_of):
    """An engine that cannot start here (ORB-SLAM3 without a vocabulary) is not pooled; the rest is."""
    backend = backend_of(warm_pool=1, default_engines="orbslam3-mono-inertial")
    assert pipeline_of(backend.pool) == ["decoder", "selector"]
    assert set(backend.pool.counts()) == set(backend.pool.services)  # counts name the pooled services only


def test_a_new_spaces_global_map_comes_from_the_pool_and_serves_its_store(backend_of, tmp_path):
    """The pool holds an idle global map beside the pipeline; a new space's map is that process, assigned the space:
    its GlobalMap service (on its control server since it was idle) answers for the space, and its store is the
    space's file under data_dir."""
    from arcoord.orchestrator.backends.base import SpaceSpec
    from arcoord.orchestrator.mapclient import space_status

    backend = backend_of(warm_pool=1, default_engines="none")
    assert "globalmap" in backend.pool.services
    idle = warm(backend)
    handle = backend.start_space(SpaceSpec("lab", max_anchors=8, anchor_ttl_s=60.0))
    assert handle.globalmap.pid == idle["globalmap"] and handle.globalmap.state is ServiceState.SERVING
    assert "ARCOORD_POOL" not in recorded_space_env(backend.data_dir, "lab")
    status = space_status(handle.globalmap.grpc)
    assert status.space == "lab" and status.keyframes == 0
    assert stats(handle.globalmap.grpc).space == "lab"
    assert (backend.data_dir / "spaces" / "lab" / "globalmap.sqlite").is_file()
    backend.stop_space("lab")
    assert not psutil.pid_exists(idle["globalmap"]) or psutil.Process(idle["globalmap"]).status() == "zombie"


def recorded_space_env(data_dir, space: str) -> dict[str, str]:
    for kind, record in records_of(data_dir):
        if kind == "space" and record["spec"]["space"] == space:
            return record["services"][0]["env"]
    raise AssertionError(f"no record of space {space}")


@pytest.mark.parametrize("backend", ["static", "kubernetes"])
def test_a_pool_asked_of_a_backend_without_one_is_refused_at_start(backend):
    with pytest.raises(ValueError, match=f"warm_pool is built for the local backend only: the '{backend}' backend"):
        OrchestratorSettings(backend=backend, warm_pool=2, token_secret=secrets.token_hex(32),
                             admin_token=secrets.token_hex(32))  # fmt: skip
