"""The pure parts of protocol version 2: negotiation, the checks of anchor requests, the JSON of anchors and
replies, and the outbox's lanes."""

from __future__ import annotations

import asyncio
import base64
import json
import math

import pytest

from arcoord.common.errors import BusError
from arcoord.common.pb import bus_pb2
from arcoord.gateway import anchors
from arcoord.gateway.anchors import InvalidAnchorRequest, parse_request
from arcoord.gateway.outbox import Outbox
from arcoord.gateway.protocol import (
    MAX_JSON_DEPTH,
    AlignmentState,
    MessageTooDeep,
    ProtocolMismatch,
    json_depth,
    negotiate,
    parse_message,
)

POSE = {"position_m": [0.0, 0.0, 1.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]}
HOST = {"type": "anchor_host", "request_id": "r1", "frame_seq": 3, "T_cam_anchor": POSE}


@pytest.mark.parametrize(
    "offered, chosen", [(None, 1), ([3, 2, 1], 3), ([2, 1], 2), ([1, 2], 1), ([7, 2], 2), ([1], 1), ([2], 2)]
)
def test_the_clients_first_version_the_gateway_speaks_is_chosen(offered, chosen):
    assert negotiate(offered) == chosen


@pytest.mark.parametrize("offered", [[4], [0, 5], [], "2", [2.0], [True], list(range(10, 30)), {"v": 2}])
def test_no_version_in_common_or_a_malformed_list_is_refused_naming_both(offered):
    with pytest.raises(ProtocolMismatch) as refused:
        negotiate(offered)
    if isinstance(offered, list) and offered and all(type(v) is int for v in offered) and len(offered) <= 16:
        expected = f"no protocol version in common: the client speaks {offered}, the gateway [3, 2, 1]"
        assert str(refused.value) == expected
    else:
        assert "protocols must be a list of 1-16 integers" in str(refused.value)


def test_alignment_changes_are_of_aligned_or_version_only():
    pose = bus_pb2.SelectedPose(global_valid=True, alignment_version=3, global_error_m=0.05)
    state = AlignmentState.of_pose(pose)
    assert state == AlignmentState(True, 3, 0.05)
    assert not state.differs(AlignmentState(True, 3, 0.5)) and state.differs(AlignmentState(True, 4, 0.05))
    assert state.differs(AlignmentState(False, 3, 0.05))
    assert AlignmentState.of_pose(bus_pb2.SelectedPose(global_error_m=math.nan)).error_m == 0.0  # JSON has no NaN


def test_a_host_request_becomes_the_global_maps_request_of_the_session():
    message = {**HOST, "space": "other", "device": "intruder", "payload_b64": base64.b64encode(b"x" * 4096).decode(),
               "ttl_s": 60, "anchor_id": "cup", "attributes": {"k": "v"}}
    request_id, request = parse_request(message, "lab", "phone")
    assert request_id == "r1"
    assert (request.op, request.space, request.device) == (bus_pb2.ANCHOR_OP_HOST, "lab", "phone")  # never the claim
    assert (request.anchor_id, request.frame_seq, request.ttl_s) == ("cup", 3, 60.0)
    assert request.payload == b"x" * 4096 and dict(request.attributes) == {"k": "v"}
    assert request.T_cam_anchor.position_m.z == 1.0 and request.T_cam_anchor.qw == 1.0


def test_optional_fields_absent_or_null_are_not_given():
    _, host = parse_request({**HOST, "anchor_id": None, "payload_b64": None, "ttl_s": None}, "lab", "phone")
    assert host.anchor_id == "" and not host.HasField("payload") and host.ttl_s == 0
    _, host = parse_request({**HOST, "anchor_id": ""}, "lab", "phone")  # the global map makes the id
    assert host.anchor_id == ""
    _, update = parse_request({"type": "anchor_update", "request_id": "u", "anchor_id": "cup", "payload_b64": ""},
                              "lab", "phone")
    assert update.HasField("payload") and update.payload == b"" and not update.HasField("T_cam_anchor")
    _, listed = parse_request({"type": "anchor_list", "request_id": "l", "anchor_id": "ignored"}, "lab", "phone")
    assert listed.op == bus_pb2.ANCHOR_OP_LIST and listed.anchor_id == ""


def test_a_quaternion_near_unit_is_normalised():
    _, request = parse_request({**HOST, "T_cam_anchor": {"position_m": [0, 0, 1], "quat_wxyz": [1.0004, 0, 0, 0]}},
                               "lab", "phone")
    assert request.T_cam_anchor.qw == 1.0


@pytest.mark.parametrize(
    "change, field",
    [
        ({"request_id": 7}, "request_id"),
        ({"request_id": ""}, "request_id"),
        ({"request_id": "x" * 65}, "request_id"),
        ({"frame_seq": -1}, "frame_seq"),
        ({"frame_seq": 2.5}, "frame_seq"),
        ({"frame_seq": True}, "frame_seq"),
        ({"frame_seq": None}, "frame_seq"),
        ({"T_cam_anchor": None}, "T_cam_anchor"),
        ({"T_cam_anchor": [0, 0, 1]}, "T_cam_anchor"),
        ({"T_cam_anchor": {"position_m": [0, 0], "quat_wxyz": [1, 0, 0, 0]}}, "T_cam_anchor.position_m"),
        ({"T_cam_anchor": {"position_m": [0, math.nan, 0], "quat_wxyz": [1, 0, 0, 0]}}, "T_cam_anchor.position_m"),
        ({"T_cam_anchor": {"position_m": [0, 0, 1], "quat_wxyz": [1, 1, 0, 0]}}, "T_cam_anchor.quat_wxyz"),
        ({"T_cam_anchor": {"position_m": [0, 0, 1], "quat_wxyz": [0, 0, 0, 0]}}, "T_cam_anchor.quat_wxyz"),
        ({"T_cam_anchor": {"position_m": [0, 0, 1], "quat_wxyz": ["1", 0, 0, 0]}}, "T_cam_anchor.quat_wxyz"),
        ({"payload_b64": base64.b64encode(b"x" * 5000).decode()}, "payload_b64"),
        ({"payload_b64": base64.b64encode(b"x" * 4097).decode()}, "payload_b64"),
        ({"payload_b64": "not base64!"}, "payload_b64"),
        ({"payload_b64": 12}, "payload_b64"),
        ({"ttl_s": -1}, "ttl_s"),
        ({"ttl_s": math.inf}, "ttl_s"),
        ({"ttl_s": "60"}, "ttl_s"),
        ({"ttl_s": 10**400}, "ttl_s"),  # a JSON integer beyond any double
        ({"T_cam_anchor": {"position_m": [0, 0, 10**400], "quat_wxyz": [1, 0, 0, 0]}}, "T_cam_anchor.position_m"),
        ({"anchor_id": "a/b"}, "anchor_id"),
        ({"anchor_id": "x" * 65}, "anchor_id"),
        ({"anchor_id": 5}, "anchor_id"),
        ({"attributes": {"k": 1}}, "attributes"),
        ({"attributes": {"": "v"}}, "attributes"),
        ({"attributes": {"k": "v" * 257}}, "attributes"),
        ({"attributes": {f"k{i}": "v" for i in range(33)}}, "attributes"),
        ({"attributes": ["k", "v"]}, "attributes"),
        ({"attributes": {"k": {"nested": "v"}}}, "attributes"),
    ],
)
def test_bad_host_requests_name_the_field(change, field):
    with pytest.raises(InvalidAnchorRequest) as refused:
        parse_request({**HOST, **change}, "lab", "phone")
    assert refused.value.field == field and str(refused.value).startswith(f"{field}: ")
    assert refused.value.request_id == (None if field == "request_id" else "r1")


@pytest.mark.parametrize(
    "message, field",
    [
        ({"type": "anchor_resolve", "request_id": "r"}, "anchor_id"),
        ({"type": "anchor_resolve", "request_id": "r", "anchor_id": ""}, "anchor_id"),
        ({"type": "anchor_delete", "request_id": "r", "anchor_id": "cup", "if_match": 3}, "if_match"),
        ({"type": "anchor_update", "request_id": "r", "anchor_id": "cup", "frame_seq": 3}, "T_cam_anchor"),
        ({"type": "anchor_update", "request_id": "r", "anchor_id": "cup", "T_cam_anchor": POSE}, "frame_seq"),
        ({"type": "anchor_update", "request_id": "r", "anchor_id": "cup", "replace_attributes": 1},
         "replace_attributes"),
    ],
)
def test_bad_requests_of_the_other_ops_name_the_field(message, field):
    with pytest.raises(InvalidAnchorRequest) as refused:
        parse_request(message, "lab", "phone")
    assert refused.value.field == field


def anchor(anchor_id: str, payload: bytes = b"", space: str = "lab") -> bus_pb2.Anchor:
    a = bus_pb2.Anchor(space=space, anchor_id=anchor_id, payload=payload, version=1, etag=f"{anchor_id}-1")
    a.T_global_anchor.qw = 1.0
    return a


def test_a_long_list_is_split_into_messages_within_the_limit():
    many = [anchor(f"a{i}", bytes([i]) * 4096) for i in range(40)]
    status, results = anchors.reply_results("r", bus_pb2.ANCHOR_OP_LIST, bus_pb2.AnchorReply(anchors=many), "lab",
                                            65536)
    assert status == "ok" and len(results) >= 3
    assert all(len(json.dumps(r).encode()) <= 65536 for r in results)
    assert [r["more"] for r in results] == [True] * (len(results) - 1) + [False]
    assert [a["anchor_id"] for r in results for a in r["anchors"]] == [f"a{i}" for i in range(40)]
    _, (empty,) = anchors.reply_results("r", bus_pb2.ANCHOR_OP_LIST, bus_pb2.AnchorReply(), "lab", 65536)
    assert empty["anchors"] == [] and empty["more"] is False


def test_replies_map_every_status_and_keep_other_spaces_out():
    for code, name in anchors.STATUS_NAMES.items():
        status, (result,) = anchors.reply_results("r", bus_pb2.ANCHOR_OP_RESOLVE,
                                                  bus_pb2.AnchorReply(status=code, message="m"), "lab", 65536)
        assert (status, result["status"], result["message"], result["anchor"]) == (name, name, "m", None)
    status, (result,) = anchors.reply_results("r", bus_pb2.ANCHOR_OP_RESOLVE, bus_pb2.AnchorReply(status=99), "lab",
                                              65536)
    assert status == result["status"] == "unavailable" and "99" in result["message"]
    elsewhere = bus_pb2.AnchorReply(anchors=[anchor("a", space="elsewhere")])
    with pytest.raises(BusError, match="space 'elsewhere'"):
        anchors.reply_results("r", bus_pb2.ANCHOR_OP_LIST, elsewhere, "lab", 65536)


def test_bus_anchors_are_checked_against_their_key():
    assert anchors.checked_anchor(anchor("cup"), "lab", "cup") == "cup"
    for bad, key_id in ((anchor("cup", space="other"), "cup"), (anchor("cup"), "mug"), (anchor("a/b"), None),
                        (anchor("cup", b"x" * 4097), "cup")):
        with pytest.raises(BusError):
            anchors.checked_anchor(bad, "lab", key_id)
    nan = anchor("cup")
    nan.T_global_anchor.position_m.x = math.nan
    with pytest.raises(BusError, match="not finite"):
        anchors.checked_anchor(nan, "lab", "cup")
    assert [anchors.removal_reason(a) for a in (b"expired", b"deleted", None, b"\xff")] == [
        "expired", "deleted", "deleted", "deleted"
    ]


def test_the_outbox_drains_control_then_results_then_the_newest_state():
    async def run() -> list:
        outbox = Outbox(control_size=2)
        outbox.put_state("anchor/a", {"type": "anchor", "v": 1})
        outbox.put_state("anchor/b", {"type": "anchor", "v": 1})
        outbox.put_state("anchor/a", {"type": "anchor", "v": 2})  # replaces a's, keeps its place
        outbox.put_result({"type": "anchor_result"})
        outbox.put_nowait({"type": "welcome"})
        outbox.put_nowait({"type": "ping"})
        with pytest.raises(asyncio.QueueFull):
            outbox.put_nowait({"type": "ping"})
        got = [await outbox.get() for _ in range(5)]
        waiting = asyncio.ensure_future(outbox.get())
        await asyncio.sleep(0.01)
        assert not waiting.done() and len(outbox) == 0
        outbox.put_state("anchors_synced", {"type": "anchors_synced"})
        got.append(await asyncio.wait_for(waiting, 1.0))
        return got

    got = asyncio.run(run())
    assert [(m["type"], m.get("v")) for m in got] == [
        ("welcome", None), ("ping", None), ("anchor_result", None), ("anchor", 2), ("anchor", 1),
        ("anchors_synced", None),
    ]


def test_control_messages_nest_within_the_limit_and_deeper_json_is_refused():
    answer = {"type": "anchor_result", "anchor": {"T_global_anchor": [[1.0, 0.0], [0.0, 1.0]]}}
    assert json_depth(answer) == 4 and parse_message(json.dumps(answer)) == answer
    assert json_depth(7) == 0 and json_depth([]) == 1 and json_depth({"a": [{}]}) == 3
    at_limit = "[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH
    assert json_depth(parse_message(at_limit)) == MAX_JSON_DEPTH
    for text in ("[" * (MAX_JSON_DEPTH + 1) + "]" * (MAX_JSON_DEPTH + 1), "[" * 100_000, '{"a":' * 50_000):
        with pytest.raises(MessageTooDeep, match="nested deeper"):
            parse_message(text)
    with pytest.raises(ValueError):
        parse_message("{")
