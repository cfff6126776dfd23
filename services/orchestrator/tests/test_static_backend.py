"""The static backend behind the real API, with real gRPC ControlServers standing in for compose's containers."""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Iterator

import pytest

from arcoord.common.errors import OrchestratorError
from arcoord.orchestrator.backends import create_backend
from arcoord.orchestrator.backends import static as static_backend
from arcoord.orchestrator.testing import StandInGlobalMap, StandInPipeline, wait_for

ADMIN = secrets.token_hex(32)
ENGINE = "orbslam3-mono-inertial"
NAMES = ("decoder", f"engine:{ENGINE}", "selector")



@pytest.fixture
def pipeline() -> Iterator[StandInPipeline]:
    with StandInPipeline("demo", "phone1", ENGINE) as pipe:
        yield pipe


@pytest.fixture
def globalmap() -> Iterator[StandInGlobalMap]:
    with StandInGlobalMap("demo") as stand_in:
        yield stand_in


@pytest.fixture
def fast_watch(monkeypatch):
    monkeypatch.setattr(static_backend, "WATCH_INTERVAL_S", 0.1)


@pytest.fixture
def static_api(serve, pipeline, globalmap, fast_watch) -> Callable:
    def start(**overrides):
        values = dict(
            backend="static", admin_token=ADMIN, static_device="demo/phone1", static_services=pipeline.setting,
            static_globalmaps=globalmap.setting, start_timeout_s=5.0,
        )
        return serve(**(values | overrides))

    return start


def body(registration, device: str = "phone1", space: str = "demo", engines: str | None = ENGINE) -> dict:
    return registration(device, space=space, engines=engines)


def test_admits_the_static_device_and_forgets_it_on_delete(static_api, pipeline, registration):
    api = static_api()
    pipeline.serve()
    assert api.http.get("/healthz").json() == {"status": "ok", "backend": "static", "devices": 0}

    reply = api.http.post("/v1/devices?wait=true", json=body(registration))
    assert reply.status_code == 201, reply.text
    services = {s["name"]: s for s in reply.json()["services"]}
    assert list(services) == list(NAMES)
    for name, service in services.items():
        assert service["grpc"] == pipeline.servers[name].address
        assert service["state"] == "serving" and service["pid"] is None and service["metrics"] == 0

    # Status through gRPC: each service's Stats, and configure reaches the real Control server.
    detail = api.http.get("/v1/devices/demo/phone1").json()
    assert detail["state"] == "running"
    assert all(s["stats"]["uptime_s"] > 0 and s["stats_error"] is None for s in detail["services"])
    configured = api.http.post(
        "/v1/devices/demo/phone1/configure",
        json={"service": "decoder", "params": {"keyframe_request_interval_s": "0.5"}},
    ).json()
    assert configured["applied"] is True
    assert pipeline.servers["decoder"].params["keyframe_request_interval_s"] == "0.5"

    assert api.http.post("/v1/devices?wait=true", json=body(registration)).status_code == 409

    # DELETE forgets the registration; the services keep serving, so the device can register again.
    assert api.http.delete("/v1/devices/demo/phone1").status_code == 204
    assert api.http.get("/v1/devices").json() == []
    assert api.http.get("/v1/devices/demo/phone1").status_code == 404
    assert api.http.delete("/v1/devices/demo/phone1").status_code == 404
    assert api.http.post("/v1/devices?wait=true", json=body(registration)).status_code == 201
    assert api.http.get("/healthz").json()["devices"] == 1


def test_a_registration_without_engines_gets_the_default_preset(static_api, pipeline, registration):
    api = static_api(default_engines=ENGINE)
    pipeline.serve()
    reply = api.http.post("/v1/devices?wait=true", json=body(registration, engines=None))
    assert reply.status_code == 201, reply.text
    assert api.http.get("/v1/devices").json()[0]["engines"] == ENGINE


@pytest.mark.parametrize(
    "device, space, engines, needle",
    [
        ("phone2", "demo", ENGINE, "serves only the device demo/phone1, not demo/phone2"),
        ("phone1", "lab", ENGINE, "serves only the device demo/phone1, not lab/phone1"),
        ("phone1", "demo", "orbslam3-mono", f"static pipeline runs {ENGINE}"),
        ("phone1", "demo", "none", f"static pipeline runs {ENGINE}"),
    ],
)
def test_other_devices_and_engines_are_refused_with_403(static_api, pipeline, registration, device, space, engines,
                                                       needle):
    api = static_api()
    pipeline.serve()
    reply = api.http.post("/v1/devices?wait=true", json=body(registration, device, space, engines))
    assert reply.status_code == 403, reply.text
    assert needle in reply.json()["detail"]
    assert api.http.get("/v1/devices").json() == []


def test_services_not_serving_in_time_are_503(static_api, pipeline, registration):
    api = static_api(start_timeout_s=1.0)
    pipeline.serve(False)
    started = time.monotonic()
    reply = api.http.post("/v1/devices?wait=true", json=body(registration))
    assert reply.status_code == 503, reply.text
    assert time.monotonic() - started < 5.0
    detail = reply.json()["detail"]
    assert f"decoder at {pipeline.servers['decoder'].address}" in detail and "NOT_SERVING" in detail
    # Once they serve, the same device is admitted.
    pipeline.serve()
    assert api.http.post("/v1/devices?wait=true", json=body(registration)).status_code == 201


def test_a_service_of_another_device_at_the_address_is_503(serve, pipeline, globalmap, registration, fast_watch):
    other = StandInPipeline("demo", "phone9", ENGINE).serve()
    try:
        pipeline.serve()
        services = pipeline.setting.replace(pipeline.servers["selector"].address, other.servers["selector"].address)
        api = serve(backend="static", admin_token=ADMIN, static_device="demo/phone1", static_services=services,
                    static_globalmaps=globalmap.setting)
        reply = api.http.post("/v1/devices?wait=true", json=body(registration))
        assert reply.status_code == 503, reply.text
        assert "is selector of demo/phone9, not selector of demo/phone1" in reply.json()["detail"]
    finally:
        other.stop()


def test_a_service_that_stops_serving_degrades_the_device(static_api, pipeline, registration):
    api = static_api()
    pipeline.serve()
    assert api.http.post("/v1/devices?wait=true", json=body(registration)).status_code == 201
    pipeline.servers["selector"].set_serving(False)

    def state(wanted):
        detail = api.http.get("/v1/devices/demo/phone1").json()
        return detail if detail["state"] == wanted else None

    detail = wait_for(lambda: state("degraded"), what="the device to be degraded")
    selector = next(s for s in detail["services"] if s["name"] == "selector")
    assert selector["state"] == "unhealthy" and "unhealthy" in selector["stats_error"]
    configure = api.http.post("/v1/devices/demo/phone1/configure", json={"service": "selector", "params": {}})
    assert configure.status_code == 409

    pipeline.servers["selector"].set_serving(True)
    wait_for(lambda: state("running"), what="the device to run again")
    pipeline.servers["decoder"].stop(0)  # gone altogether (container stopped)
    detail = wait_for(lambda: state("degraded"), what="the device to be degraded again")
    assert [s["state"] for s in detail["services"]] == ["unhealthy", "serving", "serving"]


@pytest.mark.parametrize(
    "overrides, needle",
    [
        ({"static_device": ""}, "ARCOORD_STATIC_DEVICE .* is required"),
        ({"static_device": "demo"}, "not space/device"),
        ({"static_device": "demo/a b"}, "ARCOORD_STATIC_DEVICE"),
        ({"static_services": ""}, "ARCOORD_STATIC_SERVICES .* is required"),
        ({"static_services": " , "}, "lacks decoder and selector"),
        ({"static_services": "decoder=decoder:7801"}, "lacks selector"),
        ({"static_services": "decoder=decoder,selector=selector:7802"}, "not name=host:port"),
        ({"static_services": "decoder=d:1,selector=s:2,engine:nope=e:3"}, "'engine:nope' is not a service"),
        ({"static_services": "decoder=d:1,selector=s:2,decoder=d:3"}, "names 'decoder' twice"),
        ({"static_services": "decoder=d:1,selector=s:99999"}, "not name=host:port"),
        ({"static_globalmaps": ""}, "ARCOORD_STATIC_GLOBALMAPS .* must name the global map of demo"),
        ({"static_globalmaps": "lab=globalmap:7803"}, "must name the global map of demo"),
        ({"static_globalmaps": "demo=globalmap"}, "'demo=globalmap' is not space=host:port"),
        ({"static_globalmaps": "demo=g:1,a/b=g:2"}, "ARCOORD_STATIC_GLOBALMAPS: space 'a/b'"),
        ({"static_globalmaps": "demo=g:1,demo=g:2"}, "names space 'demo' twice"),
    ],
)
def test_bad_static_settings_fail_at_start(make_settings, overrides, needle):
    values = dict(
        backend="static", admin_token=ADMIN, static_device="demo/phone1",
        static_services="decoder=decoder:7801,selector=selector:7802", static_globalmaps="demo=globalmap:7803",
    )
    with pytest.raises(OrchestratorError, match=needle):
        create_backend(make_settings(**(values | overrides)))


def test_the_static_backend_needs_an_admin_token(make_settings):
    with pytest.raises(ValueError, match="admin_token"):
        make_settings(backend="static", static_device="demo/phone1", static_services="decoder=d:1,selector=s:2")


def test_compose_style_settings_build_the_backend(make_settings):
    backend = create_backend(make_settings(
        backend="static", admin_token=ADMIN, static_device="demo/phone1",
        static_services=f"decoder=decoder:7801, engine:{ENGINE}=engine-orbslam3:7810 ,selector=selector:7802",
        static_globalmaps="demo=globalmap:7803, lab=globalmap-lab:7803",
    ))
    try:
        assert backend.name == "static" and tuple(backend.device_id) == ("demo", "phone1")
        assert [(s.name, s.address) for s in backend.services] == [
            ("decoder", "decoder:7801"), (f"engine:{ENGINE}", "engine-orbslam3:7810"), ("selector", "selector:7802")
        ]
        assert backend.engines == (ENGINE,) and backend.list() == []
        assert backend.globalmaps == {"demo": "globalmap:7803", "lab": "globalmap-lab:7803"}
    finally:
        backend.close()


def test_spaces_are_served_by_the_configured_global_maps(static_api, pipeline, globalmap, registration):
    api = static_api()
    pipeline.serve()
    reply = api.http.post("/v1/spaces", json={"space": "demo", "max_devices": 1})
    assert reply.status_code == 201, reply.text
    space = reply.json()
    assert space["globalmap"]["grpc"] == globalmap.server.address and space["globalmap"]["state"] == "serving"
    assert space["globalmap"]["pid"] is None and space["globalmap"]["metrics"] == 0 and space["store"] is None

    refused = api.http.post("/v1/spaces", json={"space": "lab"})
    assert refused.status_code == 403
    assert "runs no global map for space lab (ARCOORD_STATIC_GLOBALMAPS names demo)" in refused.json()["detail"]

    detail = api.http.get("/v1/spaces/demo").json()
    assert detail["state"] == "running" and detail["globalmap"]["stats"]["uptime_s"] > 0
    assert detail["status"] is None and detail["status_error"].startswith("status failed: UNIMPLEMENTED")

    assert api.http.post("/v1/devices?wait=true", json=body(registration)).status_code == 201
    assert [d["device"] for d in api.http.get("/v1/spaces/demo").json()["devices"]] == ["phone1"]
    # The stand-in serves no GlobalMap: the device is deleted all the same, the header says what failed.
    deleted = api.http.delete("/v1/devices/demo/phone1")
    assert deleted.status_code == 204
    forgotten = deleted.headers["X-Arcoord-Forget-Device"]
    assert forgotten.startswith("failed; space demo: ForgetDevice failed: UNIMPLEMENTED")

    globalmap.server.set_serving(False)
    wait_for(lambda: api.http.get("/v1/spaces/demo").json()["state"] == "degraded", what="the space to be degraded")
    assert api.http.get("/v1/spaces/demo").json()["globalmap"]["state"] == "unhealthy"
    anchors = api.http.get("/v1/spaces/demo/anchors")
    assert anchors.status_code == 503 and "unhealthy, not serving" in anchors.json()["detail"]
    globalmap.server.set_serving(True)
    wait_for(lambda: api.http.get("/v1/spaces/demo").json()["state"] == "running", what="the space to run again")

    # Deleting the space forgets it; compose's global map keeps running.
    assert api.http.delete("/v1/spaces/demo").status_code == 204
    assert api.http.get("/v1/spaces").json() == []
    assert api.http.post("/v1/spaces", json={"space": "demo"}).status_code == 201


def test_a_global_map_of_another_space_at_the_address_is_503(serve, pipeline, fast_watch):
    with StandInGlobalMap("lab") as other:
        api = serve(backend="static", admin_token=ADMIN, static_device="demo/phone1", static_services=pipeline.setting,
                    static_globalmaps=f"demo={other.server.address}", start_timeout_s=2.0)
        reply = api.http.post("/v1/spaces", json={"space": "demo"})
        assert reply.status_code == 503, reply.text
        assert "is globalmap of lab, not globalmap of demo (ARCOORD_STATIC_GLOBALMAPS" in reply.json()["detail"]
        assert api.http.get("/v1/spaces").json() == []


def test_on_an_authenticated_bus_the_static_backend_speaks_mutual_tls_to_the_services(serve, registration, fast_watch,
                                                                                     tmp_path):  # fmt: skip
    """compose with deploy/bus-tls.compose.yml: the services' control servers want the orchestrator's certificate
    (and answer Stats and Configure to its common name only); the static backend presents it and admits the
    device, and a caller with a service's certificate is refused Configure."""
    import grpc

    from arcoord.common import busacl, control
    from arcoord.common.bus import client_settings, open_router
    from arcoord.common.buspki import BusCA
    from arcoord.common.net import free_port
    from arcoord.common.pb import control_pb2, control_pb2_grpc
    from arcoord.common.settings import BusSettings

    ca, folder = BusCA.create(), tmp_path / "pki"
    names = (busacl.SHARED_ROUTER, busacl.ORCHESTRATOR, "decoder.demo.phone1", "selector.demo.phone1",
             f"engine.demo.phone1.{ENGINE}", "globalmap.demo")
    fields = {cn: ca.issue(folder, cn).bus_fields() for cn in names}
    endpoint = f"tls/127.0.0.1:{free_port()}"
    as_service = {"decoder": BusSettings(connect="", **fields["decoder.demo.phone1"]),
                  "selector": BusSettings(connect="", **fields["selector.demo.phone1"]),
                  f"engine:{ENGINE}": BusSettings(connect="", **fields[f"engine.demo.phone1.{ENGINE}"])}  # fmt: skip
    with (
        open_router(endpoint, **fields[busacl.SHARED_ROUTER]),
        StandInPipeline("demo", "phone1", ENGINE, tls=as_service) as pipeline,
        StandInGlobalMap("demo", tls=BusSettings(connect="", **fields["globalmap.demo"])) as globalmap,
    ):  # fmt: skip
        api = serve(backend="static", admin_token=ADMIN, static_device="demo/phone1",
                    static_services=pipeline.setting, static_globalmaps=globalmap.setting, start_timeout_s=5.0,
                    bus=client_settings(endpoint, **fields[busacl.ORCHESTRATOR]))  # fmt: skip
        pipeline.serve()
        reply = api.http.post("/v1/devices?wait=true", json=body(registration))
        assert reply.status_code == 201, reply.text
        detail = api.http.get("/v1/devices/demo/phone1").json()
        assert all(s["stats"]["uptime_s"] > 0 and s["stats_error"] is None for s in detail["services"])
        # a plain channel gets nowhere, and a service's certificate may not configure another service
        address = pipeline.servers["decoder"].address
        with pytest.raises(grpc.RpcError), grpc.insecure_channel(address) as plain:
            control_pb2_grpc.ControlStub(plain).Stats(control_pb2.StatsRequest(), timeout=2)
        with control.channel(address, as_service["selector"]) as foreign, pytest.raises(grpc.RpcError) as refused:
            control_pb2_grpc.ControlStub(foreign).Configure(
                control_pb2.ConfigureRequest(params={"keyframe_request_interval_s": "0.1"}), timeout=2)
        assert refused.value.code() is grpc.StatusCode.PERMISSION_DENIED
