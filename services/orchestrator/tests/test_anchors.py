"""Anchors through REST: bodies checked before any gRPC call, the HTTP meaning of the global map's answers, the
OpenAPI description, and the round trip through a real global map process over gRPC."""

from __future__ import annotations

import base64
import json
import os
import secrets
import signal

import numpy as np
import pytest

from arcoord.common import keys
from arcoord.common.bus import open_session, reliable_publisher
from arcoord.common.pb import bus_pb2
from arcoord.common.settings import BusSettings
from arcoord.orchestrator import api as api_module
from arcoord.orchestrator.mapclient import AnchorRefusedError
from arcoord.orchestrator.testing import StandInGlobalMap, StandInPipeline, wait_for

ADMIN = secrets.token_hex(32)
POSE = {"position_m": [0.5, -0.25, 2.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]}



def frame_keyframe(space: str, device: str, engine: str = "vio", keypoints: int = 40) -> bus_pb2.Keyframe:
    """A metric, gravity-aligned engine keyframe: the first such one fixes a space's frame."""
    rng = np.random.default_rng(7)
    message = bus_pb2.Keyframe(
        engine=engine, map_epoch=0, keyframe_id=1, descriptor_bytes=32, fx_px=458.0, fy_px=457.0, cx_px=320.0,
        cy_px=240.0, metric=True, gravity_aligned=True, keypoint_scale_factor=1.2,
        descriptors=rng.integers(0, 256, keypoints * 32, dtype=np.uint8).tobytes(),
    )  # fmt: skip
    message.header.space, message.header.device, message.header.frame_seq = space, device, 1
    message.T_local_cam.qw = message.T_body_cam.qw = 1.0
    for x, y in rng.uniform(0, 480, (keypoints, 2)):
        message.keypoints.add(x_px=x, y_px=y, landmark_id=-1)
    return message


def fix_the_space_frame(api, router_endpoint: str, space: str, device: str = "phone0") -> None:
    """Publish a device's keyframe on the bus until the space's global map has fixed its frame on it (admin anchors
    are placed in that frame)."""
    bus = BusSettings(mode="client", connect=router_endpoint)
    with open_session(bus) as session:
        publisher = reliable_publisher(session, keys.keyframe(space, device, "vio"))

        def fixed() -> bool:
            publisher.put(frame_keyframe(space, device).SerializeToString())
            return bool((api.http.get(f"/v1/spaces/{space}").json()["status"] or {}).get("frame_fixed"))

        wait_for(fixed, what=f"the frame of space {space} to be fixed")


@pytest.fixture
def stand_in_api(serve):
    """An orchestrator over the static backend whose space ``demo`` has a global map that serves Control and health
    but no GlobalMap: every anchor call that reaches it fails (503), so a 422 proves none was made."""
    with StandInPipeline("demo", "phone1") as pipeline, StandInGlobalMap("demo") as globalmap:
        api = serve(backend="static", admin_token=ADMIN, static_device="demo/phone1", static_services=pipeline.setting,
                    static_globalmaps=globalmap.setting, default_engines="none", start_timeout_s=5.0)
        assert api.http.post("/v1/spaces", json={"space": "demo"}).status_code == 201
        yield api


def with_pose(**change) -> dict:
    return {"T_global_anchor": {**POSE, **change}}


@pytest.mark.parametrize(
    "method, path, body, needle",
    [
        ("post", "", with_pose(quat_wxyz=[2.0, 0.0, 0.0, 0.0]), "unit quaternion"),
        ("post", "", with_pose(quat_wxyz=[0.0, 0.0, 0.0, 0.0]), "unit quaternion"),
        ("post", "", with_pose(position_m=[0.0, 1.0]), "position_m"),
        ("post", "", with_pose(position_m=[0.0, 1.0, float("nan")]), "finite"),
        ("post", "", with_pose(position_m=[0.0, 1.0, float("inf")]), "finite"),
        ("post", "", {}, "T_global_anchor"),
        ("post", "", {**with_pose(), "anchor_id": "a b"}, "anchor_id"),
        ("post", "", {**with_pose(), "anchor_id": "x" * 65}, "anchor_id"),
        ("post", "", {**with_pose(), "payload_b64": base64.b64encode(b"x" * 4097).decode()}, "4097 bytes"),
        ("post", "", {**with_pose(), "payload_b64": "not base64!"}, "base64"),
        ("post", "", {**with_pose(), "ttl_s": 0}, "ttl_s"),
        ("post", "", {**with_pose(), "ttl_s": -5}, "ttl_s"),
        ("post", "", {**with_pose(), "attributes": {f"k{i}": "v" for i in range(33)}}, "at most 32 attributes"),
        ("post", "", {**with_pose(), "attributes": {"": "v"}}, "attribute names"),
        ("post", "", {**with_pose(), "attributes": {"k": "v" * 1025}}, "at most 1024 characters"),
        ("post", "", {**with_pose(), "colour": "red"}, "colour"),
        ("put", "/cup", {}, "name at least one field"),
        ("put", "/cup", with_pose(quat_wxyz=[1.0, 1.0, 0.0, 0.0]), "unit quaternion"),
        ("put", "/cup", {"payload_b64": "@@@@"}, "base64"),
        ("get", "/a.b", None, "anchor_id"),
        ("put", "/a.b", {"ttl_s": 5}, "anchor_id"),
        ("delete", "/a.b", None, "anchor_id"),
    ],
)
def test_bad_anchor_requests_are_422_before_any_global_map_call(stand_in_api, method, path, body, needle):
    headers = {"If-Match": '"e1"'} if method == "put" else {}
    if body is not None:  # as text: httpx writes no NaN or Infinity, which JSON parsers read (and pydantic refuses)
        headers["Content-Type"] = "application/json"
    content = json.dumps(body) if body is not None else None
    reply = stand_in_api.http.request(method.upper(), f"/v1/spaces/demo/anchors{path}", headers=headers,
                                      content=content)
    assert reply.status_code == 422, reply.text
    assert needle in reply.text


def test_a_valid_anchor_request_reaches_the_global_map(stand_in_api):
    """The contrast of the 422s above: a valid body is forwarded (and fails here: the stand-in serves no GlobalMap).
    An update needs If-Match (428) before anything is forwarded."""
    http = stand_in_api.http
    reply = http.post("/v1/spaces/demo/anchors", json={**with_pose(quat_wxyz=[0.7071, 0, 0.7071, 0]), "ttl_s": 60})
    assert reply.status_code == 503, reply.text
    assert "did not answer Anchors: UNIMPLEMENTED" in reply.json()["detail"]
    missing = http.put("/v1/spaces/demo/anchors/cup", json={"ttl_s": 5})
    assert missing.status_code == 428 and "If-Match" in missing.json()["detail"]
    assert http.get("/v1/spaces/ghost/anchors").status_code == 404
    assert http.post("/v1/spaces/ghost/anchors", json=with_pose()).status_code == 404


@pytest.mark.parametrize(
    "status, op, code",
    [
        (bus_pb2.ANCHOR_STATUS_NOT_FOUND, bus_pb2.ANCHOR_OP_RESOLVE, 404),
        (bus_pb2.ANCHOR_STATUS_CONFLICT, bus_pb2.ANCHOR_OP_HOST, 409),  # the id exists
        (bus_pb2.ANCHOR_STATUS_CONFLICT, bus_pb2.ANCHOR_OP_UPDATE, 412),  # the etag is not If-Match
        (bus_pb2.ANCHOR_STATUS_CONFLICT, bus_pb2.ANCHOR_OP_DELETE, 412),
        (bus_pb2.ANCHOR_STATUS_INVALID, bus_pb2.ANCHOR_OP_HOST, 422),
        (bus_pb2.ANCHOR_STATUS_QUOTA, bus_pb2.ANCHOR_OP_HOST, 403),
        (bus_pb2.ANCHOR_STATUS_NOT_PLACED, bus_pb2.ANCHOR_OP_HOST, 409),
        (99, bus_pb2.ANCHOR_OP_HOST, 502),  # a status this orchestrator does not know
    ],
)
def test_anchor_status_to_http(status, op, code):
    assert api_module._error_status(AnchorRefusedError(status, op, "refused")) == code


def test_openapi_describes_spaces_and_anchors(api):
    schema = api.http.get("/openapi.json").json()
    paths = schema["paths"]
    assert {"/v1/spaces", "/v1/spaces/{space}", "/v1/spaces/{space}/anchors",
            "/v1/spaces/{space}/anchors/{anchor_id}"} <= set(paths)  # fmt: skip
    assert {t for p in paths.values() for op in p.values() for t in op["tags"]} >= {"devices", "spaces", "anchors"}
    for path, operations in paths.items():
        for method, operation in operations.items():
            if path.startswith("/v1/"):
                assert "401" in operation["responses"], (method, path)
            if path.startswith("/v1/spaces/{space}/anchors"):
                assert {"404", "503"} <= set(operation["responses"]), (method, path)
    anchor = paths["/v1/spaces/{space}/anchors/{anchor_id}"]
    assert {"412", "428", "422"} <= set(anchor["put"]["responses"])
    assert "ETag" in anchor["get"]["responses"]["200"]["headers"]
    assert "ETag" in paths["/v1/spaces/{space}/anchors"]["post"]["responses"]["201"]["headers"]
    assert {"403", "409", "503"} <= set(paths["/v1/spaces"]["post"]["responses"])
    assert "403" in paths["/v1/devices"]["post"]["responses"]
    assert "X-Arcoord-Forget-Device" in paths["/v1/devices/{space}/{device}"]["delete"]["responses"]["204"]["headers"]


def test_anchor_round_trip_through_the_real_global_map(serve, registration, router_endpoint):
    api = serve()
    http = api.http
    assert http.post("/v1/spaces", json={"space": "lab", "max_anchors": 1, "anchor_ttl_s": 3600}).status_code == 201
    assert http.get("/v1/spaces/lab/anchors").json() == {"anchors": []}
    not_placed = http.post("/v1/spaces/lab/anchors", json=with_pose())
    assert not_placed.status_code == 409, not_placed.text  # no frame to place it in yet
    fix_the_space_frame(api, router_endpoint, "lab")

    payload = base64.b64encode(b"\x00cup of tea").decode()
    body = {"anchor_id": "cup", **with_pose(), "payload_b64": payload, "attributes": {"kind": "mug"}}
    hosted = http.post("/v1/spaces/lab/anchors", json=body)
    assert hosted.status_code == 201, hosted.text
    anchor = hosted.json()
    etag = hosted.headers["ETag"]
    assert etag == f'"{anchor["etag"]}"' and anchor["etag"]
    assert hosted.headers["Location"] == "/v1/spaces/lab/anchors/cup"
    assert (anchor["space"], anchor["anchor_id"], anchor["created_by"]) == ("lab", "cup", "")
    assert anchor["T_global_anchor"]["position_m"] == pytest.approx(POSE["position_m"])
    assert anchor["T_global_anchor"]["quat_wxyz"] == pytest.approx(POSE["quat_wxyz"])
    assert (anchor["payload_b64"], anchor["attributes"], anchor["version"]) == (payload, {"kind": "mug"}, 1)
    assert anchor["expires_at"] is not None  # the space's anchor_ttl_s

    resolved = http.get("/v1/spaces/lab/anchors/cup")
    assert resolved.status_code == 200 and resolved.headers["ETag"] == etag
    assert [a["anchor_id"] for a in http.get("/v1/spaces/lab/anchors").json()["anchors"]] == ["cup"]
    assert http.post("/v1/spaces/lab/anchors", json=body).status_code == 409  # the id exists
    assert http.post("/v1/spaces/lab/anchors", json=with_pose()).status_code == 403  # its quota of 1 anchor
    assert http.get("/v1/spaces/lab").json()["status"]["anchors"] == 1

    # Updates need the current etag.
    stale = http.put("/v1/spaces/lab/anchors/cup", json={"attributes": {"kind": "cup"}}, headers={"If-Match": '"x"'})
    assert stale.status_code == 412, stale.text
    moved = http.put(
        "/v1/spaces/lab/anchors/cup", json={**with_pose(position_m=[1.0, 2.0, 3.0]), "attributes": {"kind": "cup"}},
        headers={"If-Match": etag},
    )  # fmt: skip
    assert moved.status_code == 200, moved.text
    assert moved.headers["ETag"] != etag and moved.json()["version"] == 2
    assert moved.json()["attributes"] == {"kind": "cup"}
    assert moved.json()["T_global_anchor"]["position_m"] == pytest.approx([1.0, 2.0, 3.0])
    assert http.put("/v1/spaces/lab/anchors/ghost", json={"ttl_s": 5}, headers={"If-Match": "*"}).status_code == 404

    # The anchor outlives a global map killed with SIGKILL: it is started again on the same store.
    globalmap = http.get("/v1/spaces/lab").json()["globalmap"]
    os.kill(globalmap["pid"], signal.SIGKILL)

    def serving_again():
        g = http.get("/v1/spaces/lab").json()["globalmap"]
        return g["state"] == "serving" and g["pid"] != globalmap["pid"]

    wait_for(serving_again, what="the global map to serve again")
    kept = http.get("/v1/spaces/lab/anchors/cup")
    # the global map saves an anchor's change before it answers: the move just before the kill is kept
    assert kept.status_code == 200 and kept.headers["ETag"] == moved.headers["ETag"], (kept.headers, etag)
    current = kept.headers["ETag"]

    # A device's deletion asks the global map to forget it.
    assert http.post("/v1/devices?wait=true", json=registration("phone1")).status_code == 201
    deleted = http.delete("/v1/devices/lab/phone1")
    assert deleted.status_code == 204 and deleted.headers["X-Arcoord-Forget-Device"].startswith("ok; ")

    assert http.delete("/v1/spaces/lab/anchors/cup", headers={"If-Match": '"stale"'}).status_code == 412
    assert http.delete("/v1/spaces/lab/anchors/cup", headers={"If-Match": current}).status_code == 204
    assert http.get("/v1/spaces/lab/anchors/cup").status_code == 404
    assert http.delete("/v1/spaces/lab/anchors/cup").status_code == 404
