"""PROTOCOL.md's test vectors are what the reference implementation produces, and its version 2 examples are
what the gateway accepts and builds."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest

from arcoord.common import auth, wire
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import pose_matrix
from arcoord.device.sdk.anchors import Anchor, cam_from_local, local_from_global, matrix_from_json
from arcoord.gateway import anchors
from arcoord.gateway.protocol import SUPPORTED_PROTOCOLS, AlignmentState, ProtocolMismatch, negotiate
from arcoord.gateway.settings import GatewaySettings

DOC = Path(__file__).resolve().parents[1] / "PROTOCOL.md"
KEY = bytes(range(32))
SID = 0x0102030405060708
SPACE, DEVICE = "lab", "phone-1"
V1_WELCOME = {"type", "session_id", "space", "device", "udp", "expires_at", "next_uplink_seq", "next_downlink_seq"}


def doc_hex_blocks() -> str:
    """Every fenced block of hex digits, lines joined."""
    blocks = re.findall(r"```\n([0-9a-f\n]+)```", DOC.read_text())
    return "|".join(b.replace("\n", "") for b in blocks)


def version_blocks(heading: str = "## 8. Version 2", end: str = "## 9. Version 3") -> list[list[dict]]:
    """The JSON objects of each fenced json block of one section, block by block."""
    text = DOC.read_text()
    section = text[text.index(heading):]
    section = section[:section.index(end)] if end and end in section else section
    decoder, blocks = json.JSONDecoder(), []
    for block in re.findall(r"```json\n(.*?)```", section, re.S):
        objects, at = [], 0
        while block[at:].strip():
            at += len(block[at:]) - len(block[at:].lstrip())
            value, at = decoder.raw_decode(block, at)
            objects.append(value)
        blocks.append(objects)
    return blocks


def test_the_test_vectors_match():
    vectors = doc_hex_blocks()
    assert wire.encode(wire.HELLO, SID, 1, b"", KEY).hex() in vectors
    imu = wire.imu_array([1_000_000_000], [[0.5, -0.25, 1.0]], [[0.0, 0.0, 9.80665]])
    (body,) = wire.video_bodies(7, 1_000_000_000, True, bytes.fromhex("000000016588"), imu, None)
    assert wire.encode(wire.VIDEO, SID, 2, body, KEY).hex() in vectors
    assert auth.session_key("arcoord-example-secret-of-32-bytes!!", 42).hex() in vectors


def version_2_blocks() -> list[list[dict]]:
    return version_blocks()


def test_the_version_3_welcome_and_vectors_are_the_implementations():
    (welcome,), = version_blocks("## 9. Version 3", "")
    assert set(welcome) == V1_WELCOME | {"protocol", "connection_nonce"} and welcome["protocol"] == 3
    nonce = base64.b64decode(welcome["connection_nonce"], validate=True)
    assert nonce == bytes(range(0xA0, 0xB0)) and len(nonce) == auth.CONNECTION_NONCE_BYTES
    key = auth.connection_key(KEY, nonce)
    vectors, text = doc_hex_blocks(), DOC.read_text()
    assert key.hex() in vectors and wire.seal(wire.HELLO, SID, 1, b"", key).hex() in vectors
    imu = wire.imu_array([1_000_000_000], [[0.5, -0.25, 1.0]], [[0.0, 0.0, 9.80665]])
    (body,) = wire.video_bodies(7, 1_000_000_000, True, bytes.fromhex("000000016588"), imu, None)
    assert wire.seal(wire.VIDEO, SID, 2, body, key).hex() in vectors
    assert wire.seal(wire.POSE, SID, 1, b"hello", key).hex() in vectors
    for type_, seq in ((wire.HELLO, 1), (wire.VIDEO, 2), (wire.POSE, 1)):
        assert f"nonce `{wire.aead_nonce(type_, seq).hex()}`" in text
    assert f"version byte **{wire.SEALED_VERSION}**" in text
    assert negotiate([3, 2, 1]) == 3 and SUPPORTED_PROTOCOLS[0] == 3


def test_the_documented_limits_are_the_implemented_ones():
    text = DOC.read_text()
    assert f"at most **{wire.MAX_DATAGRAM_BYTES} bytes**" in text
    assert f"a body has at most {wire.BODY_ROOM} bytes" in text
    assert f"`{wire.VIDEO_ROOM} - imu_len`" in text
    assert f"{wire.MAX_IMU_SAMPLES} samples" in text
    assert f"(1 .. {wire.MAX_FRAGMENTS})" in text
    assert f"window of the {wire.REPLAY_WINDOW} newest" in text
    defaults = {name: field.default for name, field in GatewaySettings.model_fields.items()}
    assert (f"by default {defaults['datagram_rate_hz']:g} datagrams a second after a burst of "
            f"{defaults['datagram_burst']}") in " ".join(text.split())
    assert (f"{defaults['control_rate_hz']:g} WebSocket messages a second after a burst of "
            f"{defaults['control_burst']}") in " ".join(text.split())


def test_the_documented_version_2_limits_are_the_implemented_ones():
    text = " ".join(DOC.read_text()[DOC.read_text().index("## 8. Version 2"):].split())
    defaults = GatewaySettings.model_fields
    assert f"valid base64 of at most {anchors.MAX_PAYLOAD_BYTES} bytes" in text
    assert f"an object of at most {anchors.MAX_ATTRIBUTES} entries" in text
    assert f"strings of at most {anchors.MAX_ATTRIBUTE_CHARS} characters" in text
    assert f"a string of 1-{anchors.MAX_REQUEST_ID_CHARS} characters" in text
    assert f"norm within {anchors.UNIT_QUATERNION_TOLERANCE:g} of 1" in text
    assert f"`if_match` a string of at most {anchors.MAX_ETAG_CHARS} characters" in text
    assert f"A session may have {defaults['max_outstanding_anchor_requests'].default} requests outstanding" in text
    assert f"did not answer within {defaults['anchor_request_timeout_s'].default:g} s" in text
    assert "list of 1-16 integers" in text
    assert all(f"| `{status}` |" in text for status in anchors.STATUSES)
    with pytest.raises(ProtocolMismatch) as refused:
        negotiate([4])
    assert f"`{refused.value}`" in text


def anchor_pb(value: dict) -> bus_pb2.Anchor:
    """The bus Anchor a JSON anchor of the document stands for."""
    anchor = bus_pb2.Anchor(
        space=SPACE, anchor_id=value["anchor_id"], created_by=value["created_by"], etag=value["etag"],
        payload=base64.b64decode(value["payload_b64"]), version=value["version"],
        expires_unix_ms=value["expires_at_ms"], updated_unix_ms=value["updated_at_ms"],
    )
    anchor.attributes.update(value["attributes"])
    pose = value["T_global_anchor"]
    anchor.T_global_anchor.position_m.x, anchor.T_global_anchor.position_m.y, anchor.T_global_anchor.position_m.z = (
        pose["position_m"]
    )
    anchor.T_global_anchor.qw, anchor.T_global_anchor.qx, anchor.T_global_anchor.qy, anchor.T_global_anchor.qz = (
        pose["quat_wxyz"]
    )
    return anchor


def request_json(kind: str, request_id: str, request: bus_pb2.AnchorRequest) -> dict:
    """The JSON of the request the gateway made (the inverse of ``parse_request`` for the document's examples)."""
    out: dict = {"type": kind, "request_id": request_id}
    if request.anchor_id:
        out["anchor_id"] = request.anchor_id
    if request.if_match:
        out["if_match"] = request.if_match
    if request.HasField("T_cam_anchor"):
        out["frame_seq"], out["T_cam_anchor"] = request.frame_seq, anchors.pose_json(request.T_cam_anchor)
    if request.HasField("payload"):
        out["payload_b64"] = base64.b64encode(request.payload).decode()
    if request.ttl_s:
        out["ttl_s"] = request.ttl_s
    if request.attributes:
        out["attributes"] = dict(request.attributes)
        if request.op == bus_pb2.ANCHOR_OP_UPDATE:
            out["replace_attributes"] = request.replace_attributes
    return out


def check_example(value: dict, block: list[dict]) -> None:
    kind = value.get("type")
    if kind == "hello":
        assert negotiate(value.get("protocols")) == 2 and value["protocols"][0] in SUPPORTED_PROTOCOLS
    elif kind == "welcome":
        assert set(value) == V1_WELCOME | {"protocol"} and value["protocol"] == 2
    elif kind == "alignment":
        assert AlignmentState(value["aligned"], value["version"], value["error_m"]).message() == value
    elif kind == "anchor":
        assert anchors.anchor_message(anchor_pb(value["anchor"])) == value
        sdk = Anchor.from_json(value["anchor"])  # and what the SDK makes of it
        assert sdk.payload == base64.b64decode(value["anchor"]["payload_b64"]) and sdk.version == 1
    elif kind == "anchor_removed":
        assert anchors.removed_message(value["anchor_id"], anchors.removal_reason(value["reason"].encode())) == value
    elif kind == "anchors_synced":
        assert anchors.synced_message(value["count"], value["answered"]) == value
    elif kind in anchors.REQUEST_OPS:
        refusal = next((m for m in block if m.get("type") == "anchor_result" and m["status"] == "invalid"
                        and m["request_id"] == value["request_id"]), None)
        if refusal is not None:
            with pytest.raises(anchors.InvalidAnchorRequest) as refused:
                anchors.parse_request(value, SPACE, DEVICE)
            assert anchors.result_message(refused.value.request_id, "invalid", str(refused.value)) == refusal
        else:
            request_id, request = anchors.parse_request(value, SPACE, DEVICE)
            assert (request.space, request.device, request.op) == (SPACE, DEVICE, anchors.REQUEST_OPS[kind])
            assert request_json(kind, request_id, request) == value
    elif kind == "anchor_result":
        if value["status"] in (anchors.UNAVAILABLE, anchors.BUSY):
            assert anchors.result_message(value["request_id"], value["status"], value["message"]) == value
        elif value["status"] != "invalid" or not any(m.get("request_id") == value["request_id"] for m in block
                                                      if m is not value):
            code = next(c for c, name in anchors.STATUS_NAMES.items() if name == value["status"])
            shown = [value["anchor"]] if value["anchor"] else value["anchors"]
            reply = bus_pb2.AnchorReply(status=code, message=value["message"], anchors=[anchor_pb(a) for a in shown])
            op = bus_pb2.ANCHOR_OP_LIST if value["anchors"] else bus_pb2.ANCHOR_OP_RESOLVE
            status, results = anchors.reply_results(value["request_id"], op, reply, SPACE, 65536)
            assert (status, results) == (value["status"], [value])
    elif "example" not in value:
        raise AssertionError(f"an example of an unknown type: {value!r:.200}")


def test_every_version_2_example_is_what_the_gateway_accepts_and_builds():
    blocks = version_2_blocks()
    kinds = {value.get("type") for block in blocks for value in block}
    needed = {"hello", "welcome", "alignment", "anchor", "anchor_removed", "anchors_synced", "anchor_result",
              *anchors.REQUEST_OPS}
    assert needed <= kinds, f"not shown: {needed - kinds}"
    for block in blocks:
        for value in block:
            check_example(value, block)


def test_the_worked_example_is_the_sdks_arithmetic():
    examples = {v["example"]: v for block in version_2_blocks() for v in block if "example" in v}
    m = {name: {k: matrix_from_json(v) for k, v in example.items() if k.startswith("T_")}
         for name, example in examples.items()}
    host, show = m["host"], m["show"]
    assert np.allclose(cam_from_local(host["T_local_cam"], host["T_local_anchor"]), host["T_cam_anchor"], atol=1e-12)
    assert np.allclose(local_from_global(show["T_local_cam"], show["T_global_cam"], show["T_global_anchor"]),
                       show["T_local_anchor"], atol=1e-12)
    # the anchor_host example is this request, and its answer is where the global map places it
    messages = [v for block in version_2_blocks() for v in block]
    request = next(v for v in messages if v.get("type") == "anchor_host" and v["request_id"] == "7")
    assert request["frame_seq"] == 41
    assert np.allclose(matrix_from_json(request["T_cam_anchor"]), host["T_cam_anchor"], atol=1e-12)
    answer = next(v for v in messages if v.get("type") == "anchor_result" and v["request_id"] == "7")
    placed = show["T_global_cam"] @ host["T_cam_anchor"]
    assert np.allclose(matrix_from_json(answer["anchor"]["T_global_anchor"]), placed, atol=1e-12)
    assert np.allclose(show["T_global_anchor"], placed, atol=1e-12)
    assert np.allclose(host["T_local_cam"], show["T_local_cam"]) and np.allclose(
        pose_matrix(anchor_pb(answer["anchor"]).T_global_anchor), placed, atol=1e-12
    )
