"""Mutual TLS on the bus: a real router and clients on loopback with certificates from ``buspki``."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from arcoord.common import bustls, keys
from arcoord.common.bus import client_settings, open_router, open_session
from arcoord.common.buspki import BusCA, common_name_of
from arcoord.common.errors import BusError
from arcoord.common.net import free_port
from arcoord.common.settings import BusSettings


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A bus CA with a router's and two services' certificates, and a rogue CA's certificate for a gateway."""
    folder = tmp_path_factory.mktemp("pki")
    ca = BusCA.create()
    ca.save(folder / "ca")
    rogue = BusCA.create("rogue CA").issue(folder / "rogue", "gateway")
    return {
        "router": ca.issue(folder, "router"),
        "gateway": ca.issue(folder, "gateway"),
        "decoder": ca.issue(folder, "decoder.lab.phone1"),
        "rogue": rogue,
        "folder": folder,
    }


@pytest.fixture
def tls_router(pki):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with open_router(endpoint, **pki["router"].bus_fields()):
        yield endpoint


def test_services_with_ca_signed_certificates_talk_over_mutual_tls(pki, tls_router):
    received, done = [], threading.Event()
    with (
        open_session(client_settings(tls_router, **pki["gateway"].bus_fields())) as gateway,
        open_session(client_settings(tls_router, **pki["decoder"].bus_fields())) as decoder,
    ):
        decoder.declare_subscriber(keys.video("lab", "phone1"), lambda s: (received.append(s), done.set()))
        time.sleep(0.3)
        gateway.put(keys.video("lab", "phone1"), b"access unit")
        assert done.wait(5.0)
    assert received[0].payload.to_bytes() == b"access unit"
    assert common_name_of(pki["decoder"].cert) == "decoder.lab.phone1"


def test_a_client_whose_certificate_another_ca_signed_is_refused(pki, tls_router):
    # it trusts the bus's CA, so only the router can refuse it: for its certificate
    rogue = {**pki["rogue"].bus_fields(), "tls_ca": str(pki["router"].ca)}
    with pytest.raises(BusError, match="cannot open"):
        with open_session(client_settings(tls_router, **rogue)):
            pass


def _raw_client(connect: str, entries: dict) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for path, value in entries.items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def test_a_client_without_a_certificate_or_without_tls_is_refused(pki, tls_router):
    no_cert = _raw_client(tls_router, {"transport/link/tls/root_ca_certificate": str(pki["router"].ca)})
    plain = _raw_client(bustls.with_scheme(tls_router, "tcp"), {})
    for conf in (no_cert, plain):
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()


def test_tls_settings_come_whole_and_every_endpoint_is_tls(pki):
    fields = pki["gateway"].bus_fields()
    with pytest.raises(ValueError, match="tls_key not given"):
        BusSettings(connect="tls/127.0.0.1:7447", tls_ca=fields["tls_ca"], tls_cert=fields["tls_cert"])
    with pytest.raises(ValueError, match="not tls"):
        BusSettings(connect="tcp/127.0.0.1:7447", **fields)
    with pytest.raises(ValueError, match="needs ARCOORD_BUS__TLS_CA"):
        BusSettings(connect="tls/127.0.0.1:7447")
    with pytest.raises(ValueError, match="no file"):
        BusSettings(connect="tls/127.0.0.1:7447", **{**fields, "tls_key": str(pki["folder"] / "missing.key")})
    bus = BusSettings(connect="tls/127.0.0.1:7447", **fields)
    assert bus.tls and bus.scheme == "tls" and BusSettings().scheme == "tcp"


def test_certificates_of_another_ca_are_not_issued_beside_a_ca_certificate(pki):
    with pytest.raises(BusError, match="another CA"):
        BusCA.create().issue(pki["folder"], "gateway")


def test_grpc_control_on_mutual_tls_answers_only_the_orchestrator_beyond_health(pki):
    import grpc

    from arcoord.common.control import ControlError, ControlServer, stats, wait_healthy

    ca = BusCA.load(pki["folder"] / "ca")
    as_bus = {cn: BusSettings(connect="", **ca.issue(pki["folder"], cn).bus_fields())
              for cn in ("orchestrator", "engine.lab.phone1.vio")}  # fmt: skip
    decoder = BusSettings(connect="", **pki["decoder"].bus_fields())
    server = ControlServer("decoder", "lab", "phone1", tls=decoder)
    server.set_serving(True)
    try:
        assert stats(server.address, tls=as_bus["orchestrator"]).device == "phone1"
        # another service of the bus may ask the health check (a container's probe), nothing more
        wait_healthy(server.address, timeout_s=5.0, tls=as_bus["engine.lab.phone1.vio"])
        with pytest.raises(grpc.RpcError) as refused:
            stats(server.address, tls=as_bus["engine.lab.phone1.vio"])
        assert refused.value.code() == grpc.StatusCode.PERMISSION_DENIED
        rogue = BusSettings(connect="", **{**pki["rogue"].bus_fields(), "tls_ca": str(pki["router"].ca)})
        for caller in (None, rogue):  # no certificate, or one of another CA: no TLS session at all
            with pytest.raises(ControlError):
                wait_healthy(server.address, timeout_s=1.0, tls=caller)
    finally:
        server.stop()
