"""Spaces over the local backend, served by uvicorn: real global map processes (``python -m arcoord.globalmap``),
their restarts, quotas, deletion, and an orchestrator restarted on the same data_dir."""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3

import psutil
import pytest

from arcoord.common.control import wait_healthy
from arcoord.orchestrator.testing import wait_for

STORE_KEY = "k" * 40



def data_dir(api) -> str:
    return str(api.runner.backend.data_dir)


def test_creating_a_space_starts_its_global_map(serve, monkeypatch, alive):
    monkeypatch.setenv("ARCOORD_TOKEN_SECRET", "must-not-reach-the-global-map-xxxxxxxxxx")
    api = serve(store_key=STORE_KEY)
    reply = api.http.post("/v1/spaces", json={"space": "lab", "max_devices": 2, "max_anchors": 50, "anchor_ttl_s": 60})
    assert reply.status_code == 201, reply.text
    body = reply.json()
    assert (body["space"], body["max_devices"], body["max_anchors"], body["anchor_ttl_s"]) == ("lab", 2, 50, 60.0)
    assert body["state"] == "running" and body["devices"] == [] and body["error"] is None
    globalmap = body["globalmap"]
    assert globalmap["name"] == "globalmap" and globalmap["state"] == "serving" and alive(globalmap["pid"])
    wait_healthy(globalmap["grpc"], timeout_s=2.0)  # the real process answers its health check
    store = f"{data_dir(api)}/spaces/lab/globalmap.sqlite"
    assert body["store"] == store
    assert globalmap["log"] == str(api.runner.backend.run_dir / "lab" / "globalmap.log")

    # The global map's env contract, and nothing of the orchestrator's own.
    env = psutil.Process(globalmap["pid"]).environ()
    assert env["ARCOORD_SPACE"] == "lab" and "ARCOORD_DEVICE" not in env
    assert env["ARCOORD_STORE_PATH"] == store and env["ARCOORD_STORE_KEY"] == STORE_KEY
    assert (env["ARCOORD_MAX_ANCHORS"], float(env["ARCOORD_ANCHOR_TTL_S"])) == ("50", 60.0)
    assert env["ARCOORD_BUS__MODE"] == "peer" and globalmap["grpc"] == f"127.0.0.1:{env['ARCOORD_GRPC_PORT']}"
    assert int(env["ARCOORD_METRICS_PORT"]) == globalmap["metrics"]
    assert "ARCOORD_TOKEN_SECRET" not in env
    assert os.getpgid(globalmap["pid"]) == globalmap["pid"]

    duplicate = api.http.post("/v1/spaces", json={"space": "lab"})
    assert duplicate.status_code == 409 and "exists" in duplicate.json()["detail"]

    listed = api.http.get("/v1/spaces").json()
    assert [(s["space"], s["state"], s["globalmap"]["pid"]) for s in listed] == [("lab", "running", globalmap["pid"])]
    detail = api.http.get("/v1/spaces/lab").json()
    assert detail["globalmap"]["stats"]["uptime_s"] > 0 and detail["globalmap"]["stats_error"] is None
    # GlobalMap.Status over gRPC: a new space, no device placed in it yet.
    assert detail["status_error"] is None, detail
    assert detail["status"]["frame_fixed"] is False and detail["status"]["maps"] == []
    assert api.http.get("/v1/spaces/nowhere").status_code == 404

    # The orchestrator's own store is encrypted with the key.
    with pytest.raises(sqlite3.DatabaseError):
        with contextlib.closing(sqlite3.connect(f"{data_dir(api)}/orchestrator.sqlite")) as plain:
            plain.execute("SELECT * FROM spaces").fetchall()


@pytest.mark.parametrize(
    "body, needle",
    [
        ({"space": "a/b"}, "space"),
        ({"space": "lab", "max_anchors": 10001}, "max_anchors"),
        ({"space": "lab", "max_anchors": 0}, "max_anchors"),
        ({"space": "lab", "max_devices": 0}, "max_devices"),
        ({"space": "lab", "anchor_ttl_s": -1}, "anchor_ttl_s"),
        ({"space": "lab", "quota": 1}, "quota"),
    ],
)
def test_bad_space_is_422(api, body, needle):
    reply = api.http.post("/v1/spaces", json=body)
    assert reply.status_code == 422 and needle in reply.text
    assert api.http.get("/v1/spaces").json() == []


def test_a_registration_creates_its_space_and_its_quota_refuses_more(serve, registration, alive):
    api = serve(space_max_devices=1, space_max_anchors=20)
    reply = api.http.post("/v1/devices?wait=true", json=registration("phone1"))
    assert reply.status_code == 201, reply.text
    space = api.http.get("/v1/spaces/lab").json()
    assert (space["max_devices"], space["max_anchors"], space["state"]) == (1, 20, "running")
    assert [d["device"] for d in space["devices"]] == ["phone1"] and space["devices"][0]["state"] == "running"
    assert alive(space["globalmap"]["pid"])

    refused = api.http.post("/v1/devices?wait=true", json=registration("phone2"))
    assert refused.status_code == 403, refused.text
    assert refused.json()["detail"] == "space lab holds its quota of 1 devices (phone1): unregister one first"
    assert 'arcoord_orchestrator_registrations_total{result="quota"} 1.0' in api.http.get("/metrics").text
    assert [d["device"] for d in api.http.get("/v1/devices").json()] == ["phone1"]

    # Deleting the device asks the global map to forget it; the outcome is in a header, never an error.
    deleted = api.http.delete("/v1/devices/lab/phone1")
    assert deleted.status_code == 204
    assert deleted.headers["X-Arcoord-Forget-Device"].startswith("ok; "), deleted.headers
    assert api.http.post("/v1/devices?wait=true", json=registration("phone2")).status_code == 201  # room again
    # The space outlives its devices; its global map runs on.
    assert api.http.get("/v1/spaces/lab").json()["globalmap"]["pid"] == space["globalmap"]["pid"]


def test_a_refused_registration_creates_no_space(api, registration):
    reply = api.http.post("/v1/devices?wait=true", json=registration(engines="orbslam3-mono-inertial"))  # no vocabulary
    assert reply.status_code == 503 and "ARCOORD_VOCABULARY" in reply.json()["detail"]
    assert api.http.get("/v1/spaces").json() == []


def test_deleting_a_space_stops_its_devices_and_global_map_and_removes_its_store(api, registration, alive):
    assert api.http.post("/v1/spaces", json={"space": "lab"}).status_code == 201
    device = api.http.post("/v1/devices?wait=true", json=registration("phone1")).json()
    space = api.http.get("/v1/spaces/lab").json()
    pids = [space["globalmap"]["pid"], *(s["pid"] for s in device["services"])]
    assert len(pids) == 3 and all(alive(pid) for pid in pids)
    folder = f"{data_dir(api)}/spaces/lab"
    assert os.path.isdir(folder)

    assert api.http.delete("/v1/spaces/lab").status_code == 204
    assert not any(alive(pid) for pid in pids)
    assert not os.path.exists(folder)
    assert api.http.get("/v1/spaces").json() == [] and api.http.get("/v1/devices").json() == []
    assert api.http.get("/v1/spaces/lab").status_code == 404
    assert api.http.delete("/v1/spaces/lab").status_code == 404
    assert api.http.get("/v1/devices/lab/phone1").status_code == 404


def test_a_killed_global_map_is_started_again_on_its_store(api, alive):
    # A space of its own: the metrics below count over the whole test process.
    created = api.http.post("/v1/spaces", json={"space": "killed"}).json()
    before = created["globalmap"]
    os.kill(before["pid"], signal.SIGKILL)

    def serving_again():
        space = api.http.get("/v1/spaces/killed").json()
        globalmap = space["globalmap"]
        return space if globalmap["state"] == "serving" and globalmap["pid"] != before["pid"] else None

    space = wait_for(serving_again, what="the global map to serve again")
    after = space["globalmap"]
    assert space["state"] == "running" and after["restarts"] == 1 and alive(after["pid"])
    assert after["grpc"] == before["grpc"] and after["stats"]["uptime_s"] >= 0
    env = psutil.Process(after["pid"]).environ()
    assert env["ARCOORD_STORE_PATH"] == created["store"] and env["ARCOORD_GENERATION"] == "1"
    metrics = api.http.get("/metrics").text
    assert 'arcoord_orchestrator_service_exits_total{device="",service="globalmap",space="killed"} 1.0' in metrics
    assert 'arcoord_orchestrator_service_restarts_total{device="",service="globalmap",space="killed"} 1.0' in metrics


def test_a_restarted_orchestrator_serves_its_spaces_again(serve, alive):
    first = serve(store_key=STORE_KEY)
    created = first.http.post("/v1/spaces", json={"space": "lab", "max_devices": 3, "max_anchors": 7}).json()
    old_pid = created["globalmap"]["pid"]
    first.close()
    assert not alive(old_pid)

    again = serve(store_key=STORE_KEY)
    spaces = again.http.get("/v1/spaces").json()
    assert [(s["space"], s["max_devices"], s["max_anchors"]) for s in spaces] == [("lab", 3, 7)]
    restored = spaces[0]
    assert restored["state"] == "running" and restored["created_at"] == created["created_at"]
    assert restored["store"] == created["store"]  # its map is where it was left
    assert restored["globalmap"]["pid"] != old_pid and alive(restored["globalmap"]["pid"])
    assert psutil.Process(restored["globalmap"]["pid"]).environ()["ARCOORD_MAX_ANCHORS"] == "7"
    assert again.http.post("/v1/spaces", json={"space": "lab"}).status_code == 409


def test_a_store_written_with_another_key_fails_at_start(serve, make_settings):
    from arcoord.common.errors import StoreError
    from arcoord.orchestrator.service import OrchestratorRunner

    serve(store_key=STORE_KEY).close()
    with pytest.raises(StoreError, match="ARCOORD_STORE_KEY"):
        OrchestratorRunner(make_settings(store_key="other" * 8))


def test_a_space_whose_global_map_does_not_start_again_is_kept_and_shown(serve, make_settings, registration):
    from arcoord.orchestrator.backends.local import DEFAULT_DATA_DIR
    from arcoord.orchestrator.spaces import STORE_FILE, Space, SpaceRecords

    records = SpaceRecords(make_settings().run_dir / DEFAULT_DATA_DIR / STORE_FILE)  # what an earlier run left
    records.add(Space.new("lab", 3, 100, 60.0))
    records.close()
    broken = serve(python="/nonexistent/python")  # no global map can start
    spaces = broken.http.get("/v1/spaces").json()
    assert [(s["space"], s["max_devices"], s["state"], s["globalmap"]) for s in spaces] == [("lab", 3, "not running",
                                                                                            None)]
    assert "cannot start globalmap" in spaces[0]["error"]
    assert "cannot start globalmap" in broken.http.get("/v1/spaces/lab").json()["status_error"]
    # A registration into it tries again, and says why it cannot.
    reply = broken.http.post("/v1/devices?wait=true", json=registration("phone1"))
    assert reply.status_code == 503 and "its global map does not start" in reply.json()["detail"]
    assert broken.http.get("/v1/spaces/lab/anchors").status_code == 503
