"""The REST API over the local backend, served by uvicorn, with real decoder and selector processes."""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import time

import httpx
import psutil
import pytest
from pydantic import ValidationError

from arcoord.common import auth
from arcoord.common.telemetry import metric_values
from arcoord.orchestrator.testing import ADMIN_TOKEN, wait_for


def test_register_get_configure_delete(api, registration, token_secret, alive):
    reply = api.http.post("/v1/devices?wait=true", json=registration("phone1"))
    assert reply.status_code == 201, reply.text
    body = reply.json()

    # The session: a token the gateway's verify_token accepts, and the key derived from its sid.
    claims = auth.verify_token(token_secret, body["token"])
    assert (claims.space, claims.device, claims.sid) == ("lab", "phone1", body["session_id"])
    assert base64.b64decode(body["session_key"]) == auth.session_key(token_secret, body["session_id"])
    assert len(base64.b64decode(body["session_key"])) == 32
    assert body["udp"] == {"host": "127.0.0.1", "port": 17600}
    assert body["ws_url"] == "ws://127.0.0.1:17601/v1/ws"
    assert body["expires_at"].startswith(time.strftime("%Y", time.gmtime(claims.expires_at)))

    # Every service is its own live process, serving.
    services = {s["name"]: s for s in body["services"]}
    assert set(services) == {"decoder", "selector"}
    assert all(s["state"] == "serving" and alive(s["pid"]) for s in services.values())
    assert len({s["pid"] for s in services.values()}) == 2

    listed = api.http.get("/v1/devices").json()
    assert [(d["space"], d["device"], d["state"]) for d in listed] == [("lab", "phone1", "running")]

    detail = api.http.get("/v1/devices/lab/phone1").json()
    assert detail["state"] == "running" and detail["session_id"] == body["session_id"]
    for service in detail["services"]:
        assert service["stats_error"] is None
        assert service["stats"]["uptime_s"] > 0
    decoder = next(s for s in detail["services"] if s["name"] == "decoder")
    assert any(name.startswith("arcoord_decoder_") for name in decoder["stats"]["values"])

    # Configure passes through to the decoder over gRPC, refusals included.
    configured = api.http.post(
        "/v1/devices/lab/phone1/configure",
        json={"service": "decoder", "params": {"keyframe_request_interval_s": "0.5"}},
    ).json()
    assert configured["applied"] is True
    assert configured["params"]["keyframe_request_interval_s"] == "0.5"
    refused = api.http.post(
        "/v1/devices/lab/phone1/configure", json={"service": "decoder", "params": {"no_such_param": "1"}}
    ).json()
    assert refused["applied"] is False and "no_such_param" in refused["message"]
    assert api.http.post("/v1/devices/lab/phone1/configure", json={"service": "nope", "params": {}}).status_code == 404

    # A second registration of the same device is refused and leaves the first one alone.
    duplicate = api.http.post("/v1/devices?wait=true", json=registration("phone1"))
    assert duplicate.status_code == 409 and "already registered" in duplicate.json()["detail"]
    assert all(alive(s["pid"]) for s in services.values())

    assert api.http.delete("/v1/devices/lab/phone1").status_code == 204
    assert not any(alive(s["pid"]) for s in services.values())
    assert api.http.get("/v1/devices").json() == []
    assert api.http.delete("/v1/devices/lab/phone1").status_code == 404


def test_unknown_device_is_404(api):
    assert api.http.get("/v1/devices/lab/ghost").status_code == 404
    assert api.http.delete("/v1/devices/lab/ghost").status_code == 404
    reply = api.http.post("/v1/devices/lab/ghost/configure", json={"service": "decoder", "params": {}})
    assert reply.status_code == 404 and "no device lab/ghost" in reply.json()["detail"]


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"space": "a/b"}, "space"),
        ({"device": "x" * 65}, "device"),
        ({"video": {"width": 640, "height": 480, "rate_hz": 30.0, "codec": "vp8"}}, "codec"),
        ({"video": {"width": 320, "height": 240, "rate_hz": 30.0}}, "does not match the calibrated camera"),
        ({"video": {"width": 640, "height": 480, "rate_hz": 0}}, "rate_hz"),
        ({"calibration": {"imu": {}}}, "invalid device calibration"),
        ({"engines": "no-such-engine"}, "unknown engine preset"),
        ({"extra": 1}, "extra"),
    ],
)
def test_bad_body_is_422(api, registration, change, needle):
    reply = api.http.post("/v1/devices?wait=true", json=registration(**change))
    assert reply.status_code == 422, reply.text
    assert needle in reply.text
    assert api.http.get("/v1/devices").json() == []


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    "spoil, needle",
    [
        (lambda b: b["calibration"]["camera"].update(fu=NAN), "every number must be finite"),
        (lambda b: b["calibration"]["camera"].update(cu=INF), "every number must be finite"),
        (lambda b: b["calibration"]["imu"].update(timeshift_cam_imu_s=NAN), "timeshift_cam_imu_s nan must be finite"),
        (lambda b: b["calibration"]["camera"].update(T_body_cam=[NAN] + [0.0] * 15), "T_body_cam must be a finite"),
        (lambda b: b["calibration"]["imu"].update(T_body_imu=[1.0, 0, 0, INF] + [0.0] * 12), "T_body_imu"),
        (lambda b: b["video"].update(rate_hz=NAN), "rate_hz"),
    ],
    ids=["nan-fu", "inf-cu", "nan-timeshift", "nan-T_body_cam", "inf-T_body_imu", "nan-rate"],
)
def test_a_non_finite_number_in_a_registration_is_422(api, registration, spoil, needle):
    body = registration("nan-phone")
    spoil(body)
    json_type = {"Content-Type": "application/json"}
    reply = api.http.post("/v1/devices?wait=true", content=json.dumps(body), headers=json_type)
    assert reply.status_code == 422, reply.text
    assert needle in reply.text
    configure = api.http.post("/v1/devices/lab/nan-phone/configure", content=b'{"service": "decoder", '
                              b'"params": {"keyframe_request_interval_s": NaN}}')  # fmt: skip
    assert configure.status_code == 422  # parameters are text, each service parses (and refuses NaN) its own
    assert api.http.get("/v1/devices").json() == []


def test_missing_field_is_422(api, registration):
    body = registration()
    del body["video"]
    reply = api.http.post("/v1/devices?wait=true", json=body)
    assert reply.status_code == 422 and "video" in reply.text


def test_admin_token_enforced(serve, registration):
    api = serve(admin_token=ADMIN_TOKEN)
    anonymous = api.http.__class__(base_url=api.runner.url)
    wrong = api.http.__class__(base_url=api.runner.url, headers={"Authorization": "Bearer nope"})
    with anonymous, wrong:
        for client in (anonymous, wrong):
            assert client.get("/v1/devices").status_code == 401
            assert client.get("/v1/clusters").status_code == 401
            assert client.post("/v1/devices?wait=true", json=registration()).status_code == 401
            assert client.delete("/v1/devices/lab/phone1").status_code == 401
            assert client.get("/v1/devices").headers["www-authenticate"] == "Bearer"
        # Operations endpoints and the API description stay open.
        assert anonymous.get("/healthz").json()["status"] == "ok"
        assert anonymous.get("/metrics").status_code == 200
        assert "/v1/devices" in anonymous.get("/openapi.json").json()["paths"]
    assert api.http.get("/v1/devices").status_code == 200  # with the right token
    assert api.http.get("/v1/clusters").json() == []  # local processes: no cluster to place on


def test_a_killed_service_is_started_again_with_the_next_generation(api, registration, alive):
    body = api.http.post("/v1/devices?wait=true", json=registration("phone3")).json()
    decoder = next(s for s in body["services"] if s["name"] == "decoder")
    selector = next(s for s in body["services"] if s["name"] == "selector")
    os.kill(decoder["pid"], signal.SIGKILL)

    def serving_again():
        detail = api.http.get("/v1/devices/lab/phone3").json()
        service = next(s for s in detail["services"] if s["name"] == "decoder")
        return detail if service["state"] == "serving" and service["pid"] != decoder["pid"] else None

    detail = wait_for(serving_again, what="the decoder to serve again")
    service = next(s for s in detail["services"] if s["name"] == "decoder")
    assert detail["state"] == "running" and service["restarts"] == 1 and alive(service["pid"])
    assert psutil.Process(service["pid"]).environ()["ARCOORD_GENERATION"] == "1"
    assert service["grpc"] == decoder["grpc"] and service["stats"]["uptime_s"] >= 0  # same place, answering
    assert next(s for s in detail["services"] if s["name"] == "selector")["pid"] == selector["pid"]  # untouched
    metrics = api.http.get("/metrics").text
    assert 'arcoord_orchestrator_service_exits_total{device="phone3",service="decoder",space="lab"} 1.0' in metrics
    assert 'arcoord_orchestrator_service_restarts_total{device="phone3",service="decoder",space="lab"} 1.0' in metrics
    assert api.http.delete("/v1/devices/lab/phone3").status_code == 204
    assert not alive(service["pid"])


def test_killed_service_beyond_the_restart_limit_is_reported(serve, registration, alive):
    api = serve(restart_limit=0)
    body = api.http.post("/v1/devices?wait=true", json=registration("phone2")).json()
    decoder = next(s for s in body["services"] if s["name"] == "decoder")
    os.kill(decoder["pid"], signal.SIGKILL)

    def degraded():
        detail = api.http.get("/v1/devices/lab/phone2").json()
        return detail if detail["state"] == "degraded" else None

    detail = wait_for(degraded, what="the device to be degraded")
    service = next(s for s in detail["services"] if s["name"] == "decoder")
    assert service["state"] == "exited" and service["exit_code"] == -signal.SIGKILL
    assert service["stats"] is None and "exited" in service["stats_error"]
    selector = next(s for s in detail["services"] if s["name"] == "selector")
    assert selector["state"] == "serving" and alive(selector["pid"])
    metrics = api.http.get("/metrics").text
    assert 'arcoord_orchestrator_service_exits_total{device="phone2",service="decoder",space="lab"} 1.0' in metrics
    configure = api.http.post("/v1/devices/lab/phone2/configure", json={"service": "decoder", "params": {}})
    assert configure.status_code == 409

    assert api.http.delete("/v1/devices/lab/phone2").status_code == 204
    assert not alive(selector["pid"])


def test_start_failure_is_503_and_leaves_nothing(api, registration):
    reply = api.http.post("/v1/devices?wait=true", json=registration(engines="orbslam3-mono-inertial"))
    assert reply.status_code == 503
    assert "ARCOORD_VOCABULARY" in reply.json()["detail"]
    assert api.http.get("/v1/devices").json() == []
    metrics = api.http.get("/metrics").text
    assert 'arcoord_orchestrator_registrations_total{result="failed"}' in metrics


def test_capacity_is_503(serve, registration):
    api = serve(max_devices=1)
    assert api.http.post("/v1/devices?wait=true", json=registration("a")).status_code == 201
    full = api.http.post("/v1/devices?wait=true", json=registration("b"))
    assert full.status_code == 503 and "at most 1" in full.json()["detail"]


def test_stopping_the_orchestrator_stops_every_device(serve, registration, alive):
    api = serve()
    pids = []
    for device in ("d1", "d2"):
        reply = api.http.post("/v1/devices?wait=true", json=registration(device))
        assert reply.status_code == 201
        pids += [s["pid"] for s in reply.json()["services"]]
    assert all(alive(pid) for pid in pids) and len(pids) == 4
    health = api.http.get("/healthz").json()
    assert health == {"status": "ok", "backend": "local", "devices": 2}
    assert "arcoord_orchestrator_devices 2.0" in api.http.get("/metrics").text
    api.close()
    assert not any(alive(pid) for pid in pids)


def raw_exchange(url: str, request: bytes, timeout_s: float = 3.0) -> bytes:
    """Send ``request`` as it is on a fresh connection; what the server answered within ``timeout_s``."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=timeout_s) as sock:
        sock.sendall(request)
        answer = b""
        try:
            while b"\r\n\r\n" not in answer:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                answer += chunk
        except TimeoutError:
            pass
    return answer


def post_head(path: str, length: int, token: str | None = None, chunked: bool = False) -> bytes:
    auth_line = f"Authorization: Bearer {token}\r\n" if token else ""
    framing = "Transfer-Encoding: chunked\r\n" if chunked else f"Content-Length: {length}\r\n"
    return (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n{auth_line}{framing}\r\n").encode()


def refused(reason: str) -> float:
    return metric_values().get(f'arcoord_orchestrator_api_refused_total{{reason="{reason}"}}', 0.0)


def test_an_anonymous_body_is_refused_before_it_is_read(serve):
    api = serve(admin_token=ADMIN_TOKEN)
    before = refused("unauthorized")
    # 64 MiB declared, 1 KiB sent: the 401 must come now, not after the server waited for the rest to parse it
    answer = raw_exchange(api.runner.url, post_head("/v1/devices", 64 << 20) + b"{" + b" " * 1023)
    assert answer.startswith(b"HTTP/1.1 401"), answer[:200]
    assert b"www-authenticate: Bearer" in answer
    anonymous = httpx.Client(base_url=api.runner.url)
    with anonymous:
        malformed = anonymous.post("/v1/devices", content=b'{"space": ', headers={"Content-Type": "application/json"})
        assert malformed.status_code == 401  # not 422: nothing of the body is looked at without the token
        assert anonymous.post("/v1/spaces/lab/anchors", content=b"[[[[").status_code == 401
        assert anonymous.get("/V1/devices").status_code == 401  # every path but the open ones
    assert refused("unauthorized") == before + 3 + 1
    with_token = api.http.post("/v1/devices", content=b'{"space": ', headers={"Content-Type": "application/json"})
    assert with_token.status_code == 422  # the admin's malformed JSON is still the validation error it was
    assert api.http.get("/v1/devices").json() == []


def test_a_body_over_the_limit_is_413_whether_declared_or_streamed(serve, registration):
    api = serve(admin_token=ADMIN_TOKEN, api_max_body_bytes=64 << 10)
    before = refused("body_too_large")
    declared = raw_exchange(api.runner.url, post_head("/v1/devices", 64 << 20, ADMIN_TOKEN) + b"{")
    assert declared.startswith(b"HTTP/1.1 413"), declared[:200]
    chunk = b" " * (16 << 10)
    streamed_body = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(6))  # 96 KiB, no length given
    streamed = raw_exchange(api.runner.url, post_head("/v1/devices", 0, ADMIN_TOKEN, chunked=True) + streamed_body)
    assert streamed.startswith(b"HTTP/1.1 413"), streamed[:200]
    reply = api.http.post("/v1/devices", content=b"x" * (65 << 10), headers={"Content-Type": "application/json"})
    assert reply.status_code == 413 and "ARCOORD_API_MAX_BODY_BYTES" in reply.json()["detail"]
    assert refused("body_too_large") == before + 3
    assert api.http.post("/v1/devices?wait=true", json=registration("small")).status_code == 201  # a real body passes
    assert api.http.delete("/v1/devices/lab/small").status_code == 204


def test_an_open_api_may_bind_only_a_loopback_address(make_settings):
    for host in ("0.0.0.0", "", "::", "192.0.2.7", "orchestrator"):
        with pytest.raises(ValidationError, match="ARCOORD_HOST.*loopback"):
            make_settings(host=host)
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert make_settings(host=host).admin_token == ""
    assert make_settings(host="0.0.0.0", admin_token=ADMIN_TOKEN).host == "0.0.0.0"


def test_registration_answers_at_once_and_its_status_follows_the_start(serve, registration):
    api = serve(admin_token=ADMIN_TOKEN)
    reply = api.http.post("/v1/devices", json=registration("phone1"))
    assert reply.status_code == 202, reply.text
    body = reply.json()
    assert reply.headers["location"] == body["status_url"] == "/v1/devices/lab/phone1"
    assert body["state"] == "starting" and {s["state"] for s in body["services"]} == {"starting"}
    assert api.http.post("/v1/devices", json=registration("phone1")).status_code == 409  # starting: taken

    own = {"Authorization": f"Bearer {body['token']}"}
    with httpx.Client(base_url=api.runner.url, timeout=30) as device:  # the device, with its own token only
        def started():
            state = device.get(body["status_url"], headers=own).json()
            return state if state["state"] != "starting" else None

        state = wait_for(started, 60, "the device started")
        assert state["state"] == "running" and state["session_id"] == body["session_id"]
        assert {s["state"] for s in state["services"]} == {"serving"}
        # Its token reads its own status, nothing else.
        for forbidden in (device.get("/v1/devices/lab/phone2", headers=own), device.get("/v1/devices", headers=own),
                          device.delete(body["status_url"], headers=own), device.get("/v1/spaces", headers=own)):
            assert forbidden.status_code == 401
        # A token of the device's earlier session no longer reads it.
        assert api.http.delete(body["status_url"]).status_code == 204
        again = api.http.post("/v1/devices?wait=true", json=registration("phone1")).json()
        assert device.get(body["status_url"], headers=own).status_code == 401
        fresh = {"Authorization": f"Bearer {again['token']}"}
        assert device.get(body["status_url"], headers=fresh).json()["state"] == "running"


def test_a_start_that_fails_in_the_background_shows_why(serve, registration, tmp_path):
    api = serve(python=str(tmp_path / "no-python"))  # every service's start fails
    reply = api.http.post("/v1/devices", json=registration("phone1"))
    assert reply.status_code == 202

    def ended():
        state = api.http.get("/v1/devices/lab/phone1").json()
        return state if state["state"] != "starting" else None

    state = wait_for(ended, 30, "the start to end")
    assert state["state"] == "failed" and "no-python" in state["error"], state
    assert api.http.get("/v1/devices").json() == []  # not a device
    metrics = api.http.get("/metrics").text
    assert 'arcoord_orchestrator_registrations_total{result="failed"}' in metrics
    # Registering again tries again (and fails again: it shows the new attempt's session).
    second = api.http.post("/v1/devices", json=registration("phone1")).json()
    assert wait_for(ended, 30, "the second start to end")["session_id"] == second["session_id"]
    assert api.http.delete("/v1/devices/lab/phone1").status_code == 204  # forgotten
    assert api.http.get("/v1/devices/lab/phone1").status_code == 404


def test_a_device_unregistered_while_starting_is_stopped_once_started(api, registration, alive):
    reply = api.http.post("/v1/devices", json=registration("phone1"))
    assert reply.status_code == 202
    assert api.http.delete("/v1/devices/lab/phone1").status_code == 204
    wait_for(lambda: api.http.get("/v1/devices/lab/phone1").status_code == 404, 60, "the device gone")
    assert api.http.get("/v1/devices").json() == []
    # the fixture checks that no service of it is left running
