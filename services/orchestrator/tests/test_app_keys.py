"""Application keys: issued and revoked by the admin, a key registers devices of its space and does nothing else,
keys survive a restart of the orchestrator, and a key's registrations are rate-limited. The real API (uvicorn)
over the static backend, with real gRPC servers standing in for compose's containers."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import httpx
import pytest

from arcoord.common.ratelimit import RateLimit
from arcoord.orchestrator import appkeys
from arcoord.orchestrator.backends import static as static_backend
from arcoord.orchestrator.testing import ADMIN_TOKEN, StandInGlobalMap, StandInPipeline

ENGINE = "orbslam3-mono-inertial"


@pytest.fixture
def pipeline() -> Iterator[StandInPipeline]:
    with StandInPipeline("lab", "phone1", ENGINE) as pipe:
        yield pipe.serve()


@pytest.fixture
def keyed_api(serve, pipeline, tmp_path, monkeypatch) -> Callable:
    monkeypatch.setattr(static_backend, "WATCH_INTERVAL_S", 0.1)
    globalmaps = [StandInGlobalMap("lab"), StandInGlobalMap("other")]

    def start(**overrides):
        values = dict(
            backend="static", admin_token=ADMIN_TOKEN, static_device="lab/phone1", static_services=pipeline.setting,
            static_globalmaps=",".join(g.setting for g in globalmaps), start_timeout_s=5.0,
            data_dir=tmp_path / "state",
        )
        return serve(**(values | overrides))

    yield start
    for g in globalmaps:
        g.stop()


def as_app(api, key: str) -> httpx.Client:
    return httpx.Client(base_url=api.runner.url, headers={"Authorization": f"Bearer {key}"}, timeout=30.0)


def test_a_key_registers_devices_of_its_space_and_nothing_else(keyed_api, registration):
    api = keyed_api()
    for space in ("lab", "other"):
        assert api.http.post("/v1/spaces", json={"space": space}).status_code == 201
    issued = api.http.post("/v1/spaces/lab/keys", json={"name": "the lab's app"})
    assert issued.status_code == 201, issued.text
    key = issued.json()["key"]
    assert key.startswith("ak_") and issued.json()["space"] == "lab"
    listed = api.http.get("/v1/spaces/lab/keys").json()
    assert [k["key_id"] for k in listed] == [issued.json()["key_id"]] and "key" not in listed[0]  # shown once
    assert key not in api.http.get("/v1/spaces/lab").text
    with as_app(api, key) as app:
        other_space = registration("phone1", space="other", engines=ENGINE)
        assert app.post("/v1/devices?wait=true", json=other_space).status_code == 403
        admitted = app.post("/v1/devices?wait=true", json=registration("phone1", space="lab", engines=ENGINE))
        assert admitted.status_code == 201, admitted.text
        assert admitted.json()["token"]
        # and nothing else: not the admin's reads, deletions, reconfiguration, keys or spaces
        refused = [
            app.get("/v1/devices"), app.get("/v1/devices/lab/phone1"), app.delete("/v1/devices/lab/phone1"),
            app.post("/v1/devices/lab/phone1/configure", json={"service": "selector", "params": {}}),
            app.get("/v1/spaces"), app.post("/v1/spaces/lab/keys", json={"name": "more"}),
            app.delete("/v1/spaces/other"), app.get("/v1/spaces/lab/anchors"),
        ]  # fmt: skip
        assert [r.status_code for r in refused] == [401] * len(refused)
        # a key with its secret changed is no key; nor is one of another shape
        forged = key[:-4] + ("AAAA" if not key.endswith("AAAA") else "BBBB")
        for bad in (forged, "ak_nothing", ADMIN_TOKEN[:-1]):
            with as_app(api, bad) as other:
                assert other.post("/v1/devices?wait=true", json=registration("phone1", space="lab")).status_code == 401
    assert api.http.get("/v1/devices/lab/phone1").status_code == 200  # the admin still sees it


def test_a_revoked_key_registers_nothing_and_keys_survive_a_restart(keyed_api, registration):
    api = keyed_api()
    assert api.http.post("/v1/spaces", json={"space": "lab"}).status_code == 201
    kept = api.http.post("/v1/spaces/lab/keys", json={"name": "kept"}).json()
    revoked = api.http.post("/v1/spaces/lab/keys", json={"name": "revoked"}).json()
    assert api.http.delete(f"/v1/spaces/lab/keys/{revoked['key_id']}").status_code == 204
    assert api.http.delete(f"/v1/spaces/lab/keys/{revoked['key_id']}").status_code == 404
    assert api.http.delete(f"/v1/spaces/other/keys/{kept['key_id']}").status_code == 404
    api.close()

    again = keyed_api()  # the same data_dir
    assert [k["key_id"] for k in again.http.get("/v1/spaces/lab/keys").json()] == [kept["key_id"]]
    body = registration("phone1", space="lab", engines=ENGINE)
    with as_app(again, revoked["key"]) as app:
        assert app.post("/v1/devices?wait=true", json=body).status_code == 401
    with as_app(again, kept["key"]) as app:
        assert app.post("/v1/devices?wait=true", json=body).status_code == 201
    # a deleted space takes its keys with it
    assert again.http.delete("/v1/spaces/lab").status_code == 204
    assert again.http.get("/v1/spaces/lab/keys").status_code == 404
    with as_app(again, kept["key"]) as app:
        assert app.post("/v1/devices?wait=true", json=body).status_code == 401


def test_a_key_registers_at_most_its_burst_at_once(keyed_api, registration):
    api = keyed_api(app_key_burst=2, app_key_registrations_per_minute=1.0)
    assert api.http.post("/v1/spaces", json={"space": "lab"}).status_code == 201
    key = api.http.post("/v1/spaces/lab/keys", json={"name": "app"}).json()["key"]
    with as_app(api, key) as app:
        # the static backend admits only lab/phone1: other devices are 403 after the gate let them through
        codes = [app.post("/v1/devices?wait=true", json=registration(f"phone{k}", space="lab")).status_code
                 for k in (7, 8, 9)]
    assert codes == [403, 403, 429]
    body = registration("phone1", space="lab", engines=ENGINE)
    assert api.http.post("/v1/devices?wait=true", json=body).status_code == 201


def test_keys_parse_match_and_the_bucket_refills():
    key, text = appkeys.new_app_key("lab", "app")
    key_id, secret = appkeys.parse(text)
    assert key_id == key.key_id and appkeys.matches(key, secret) and not appkeys.matches(key, secret[:-1] + "x")
    assert secret not in repr(key)
    for bad in ("", "ak_", text + "x", text.replace("ak_", "ka_")):
        with pytest.raises(appkeys.AppKeyError):
            appkeys.parse(bad)
    rate = RateLimit(per_minute=60.0, burst=2)
    assert [rate.take("k", now_s=0.0) for _ in range(3)] == [True, True, False]
    assert rate.take("other", now_s=0.0)  # each key its own bucket
    assert not rate.take("k", now_s=0.5) and rate.take("k", now_s=1.6)  # one a second
