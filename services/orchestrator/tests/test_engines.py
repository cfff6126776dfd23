"""A device with the ORB-SLAM3 preset: decoder, one real ORB-SLAM3 engine process, selector."""

from __future__ import annotations

import time

import pytest

pytest.importorskip("pyorbslam3")


@pytest.mark.slow
def test_orbslam3_preset_starts_serves_and_stops(serve, registration, orb_vocabulary, alive):
    api = serve(vocabulary=orb_vocabulary, start_timeout_s=120.0)
    started = time.monotonic()
    reply = api.http.post("/v1/devices?wait=true", json=registration("phone1", engines="orbslam3-mono-inertial"))
    assert reply.status_code == 201, reply.text
    start_s = time.monotonic() - started
    services = {s["name"]: s for s in reply.json()["services"]}
    assert list(services) == ["decoder", "engine:orbslam3-mono-inertial", "selector"]
    assert all(s["state"] == "serving" and alive(s["pid"]) for s in services.values())

    detail = api.http.get("/v1/devices/lab/phone1").json()
    assert detail["state"] == "running"
    engine = next(s for s in detail["services"] if s["name"] == "engine:orbslam3-mono-inertial")
    assert engine["stats"]["uptime_s"] > 0, engine

    assert api.http.delete("/v1/devices/lab/phone1").status_code == 204
    assert not any(alive(s["pid"]) for s in services.values())
    print(f"ORB-SLAM3 device serving {start_s:.1f} s after POST")
