"""The SDK's protocol version 2 against the real gateway on a real Zenoh bus: anchors hosted from the device's
own frame, shown through the newest pose, every request and its errors, the alignment, thread safety.

The global map is ``testing.StandInGlobalMap``: real Zenoh queryables and publications on the bus that follow
the global map's documented bus contract (the gateway's PROTOCOL.md, section 8.7); the real global map is
tested against the same contract in its own tests.
"""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest

from arcoord.common.errors import WireError
from arcoord.common.geometry import invert_transform, make_transform, rotation_from_quat_wxyz
from arcoord.common.poses import pose_matrix
from arcoord.device.sdk import Alignment, Anchor, AnchorError, ConnectionFailed, DeviceClient
from arcoord.device.sdk.anchors import pose_json
from arcoord.gateway import testing
from arcoord.gateway.testing import global_maps, publish_selected_pose, wait_until


def T(position, quat_wxyz=(1.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    return make_transform(rotation_from_quat_wxyz(np.asarray(quat_wxyz, dtype=float)), np.asarray(position, float))


@contextlib.contextmanager
def connected(gateway, space: str, device: str = "phone", **kwargs):
    """A DeviceClient of ``space``/``device`` whose UDP address the gateway knows (so poses reach it)."""
    with DeviceClient(testing.registration_reply(gateway, space, device), **kwargs) as client:
        assert wait_until(lambda: gateway.gateway.device_session(space, device).addr is not None, 2.0)
        yield client


def send_poses(probe_bus, client: DeviceClient, space: str, frames: list, device: str = "phone") -> None:
    """Publish the selector's poses (frame_seq, T_local_cam or None, T_global_cam or None, version) in order and
    wait for the client to have them all."""
    for frame_seq, T_local_cam, T_global_cam, version in frames:
        count = client.stats.poses_received
        publish_selected_pose(probe_bus, space, device, frame_seq, T_local_cam, T_global_cam, version, 0.03)
        assert wait_until(lambda: client.stats.poses_received > count, 2.0)  # in this order: UDP may reorder


@pytest.fixture
def global_map(probe_bus):
    with global_maps(probe_bus) as make:
        yield make


def test_host_anchor_places_a_local_pose_through_the_newest_valid_pose(gateway, probe_bus, global_map):
    space = "sdk-host"
    world = global_map(space)
    hosted: list[Anchor] = []
    with connected(gateway, space, on_anchor=hosted.append) as client:
        assert client.protocol == 3 and client.wait_anchors_synced(3.0)
        T_local_anchor = T([1, 2, 3])
        with pytest.raises(AnchorError) as refused:
            client.host_anchor(T_local_anchor)
        assert refused.value.status == "not_placed" and world.requests == []  # nothing was sent

        T5, T6, T7 = T([0, 0, 0]), T([0.5, 0, 0]), T([1, 2, 0], (0.5, 0.5, 0.5, 0.5))
        # frame 7 is the newest valid pose: 8 is not valid, 6 arrives after 7 (UDP reorders)
        send_poses(probe_bus, client, space, [(5, T5, None, 0), (7, T7, None, 0), (8, None, None, 0), (6, T6, None, 0)])
        T_global_cam7 = T([4, -2, 0], (0.5, 0.5, -0.5, -0.5))
        world.place("phone", 7, T_global_cam7)
        anchor = client.host_anchor(T_local_anchor, payload=b"\x00cup", ttl_s=60, anchor_id="cup",
                                    attributes={"kind": "mug"})
        _, request = world.requests[-1]
        assert request.frame_seq == 7 and request.payload == b"\x00cup" and request.ttl_s == 60
        assert dict(request.attributes) == {"kind": "mug"} and request.anchor_id == "cup"
        T_cam_anchor = pose_matrix(request.T_cam_anchor)
        assert np.allclose(T_cam_anchor, invert_transform(T7) @ T_local_anchor, atol=1e-9)
        assert np.allclose(T_cam_anchor, T([0, 3, 0], (0.5, -0.5, -0.5, -0.5)), atol=1e-9)  # PROTOCOL.md 8.6

        assert (anchor.anchor_id, anchor.payload, anchor.attributes, anchor.created_by, anchor.version) == (
            "cup", b"\x00cup", {"kind": "mug"}, "phone", 1
        )
        assert np.allclose(anchor.T_global_anchor, T_global_cam7 @ T_cam_anchor, atol=1e-9)
        assert anchor.expires_at_ms == anchor.updated_at_ms + 60_000 and anchor.etag == "cup-1"
        assert client.anchors["cup"] == anchor and [a.anchor_id for a in hosted] == ["cup"]  # once, not twice

        world.place("phone", 5, T([0, 0, 0]))
        at = client.host_anchor_at(5, T([0, 0, 2]))  # the global map makes the id
        assert world.requests[-1][1].frame_seq == 5 and at.anchor_id.startswith("made-")
        assert np.allclose(at.T_global_anchor, T([0, 0, 2]), atol=1e-9)


def test_anchor_in_local_through_the_newest_aligned_pose_and_none_when_not_aligned(gateway, probe_bus, global_map):
    space = "sdk-show"
    world = global_map(space)
    T_global_anchor = T([4, -2, 3], (0, 0, 0, 1))
    world.host("cup", T_global_anchor)
    with connected(gateway, space) as client:
        assert client.wait_anchors_synced(3.0) and client.anchors_sync == {
            "type": "anchors_synced", "count": 1, "answered": True
        }
        assert client.anchor_in_local("cup") is None and client.alignment == Alignment(False, 0, 0.0)
        with pytest.raises(AnchorError) as unknown:
            client.anchor_in_local("saucer")
        assert unknown.value.status == "not_found"

        T_local_cam, T_global_cam = T([1, 2, 0], (0.5, 0.5, 0.5, 0.5)), T([4, -2, 0], (0.5, 0.5, -0.5, -0.5))
        send_poses(probe_bus, client, space, [(3, T_local_cam, T_global_cam, 4)])
        newest = client.newest_pose
        assert newest.global_valid and np.allclose(newest.T_global_cam, T_global_cam, atol=1e-9)
        assert np.allclose(newest.T_local_cam, T_local_cam, atol=1e-9)
        assert client.alignment == Alignment(True, 4, 0.03)
        T_local_anchor = client.anchor_in_local("cup")
        T_global_local = T_global_cam @ invert_transform(T_local_cam)  # the transform this pose is shown with
        assert np.allclose(T_local_anchor, invert_transform(T_global_local) @ T_global_anchor, atol=1e-9)
        assert np.allclose(T_local_anchor, T([1, 2, 3]), atol=1e-9)  # PROTOCOL.md 8.6
        # the anchor moves with the map: shown where the newest message says
        world.move("cup", T([4, -2, 3.5], (0, 0, 0, 1)))
        assert wait_until(lambda: client.anchors["cup"].version == 2, 2.0)
        assert np.allclose(client.anchor_in_local("cup"), T([1, 2, 3.5]), atol=1e-9)

        # the newest pose not aligned: no anchor pose rather than a wrong one; an older aligned one does not count
        send_poses(probe_bus, client, space, [(5, T([1, 2, 0.1]), None, 4), (4, T_local_cam, T_global_cam, 4)])
        assert client.newest_pose.frame_seq == 5 and client.newest_pose.T_global_cam is None
        assert client.anchor_in_local("cup") is None and not client.alignment.aligned
        assert wait_until(lambda: not client.alignment.aligned, 2.0)  # the gateway's alignment message agrees


def test_every_request_and_its_errors(gateway, probe_bus, global_map):
    space = "sdk-req"
    world = global_map(space, max_anchors=2)
    removed: list[tuple[str, str]] = []
    with connected(gateway, space, on_anchor_removed=lambda *a: removed.append(a)) as client:
        send_poses(probe_bus, client, space, [(1, T([0, 0, 0]), None, 0)])

        def status_of(call, *args, **kwargs) -> str:
            with pytest.raises(AnchorError) as failed:
                call(*args, **kwargs)
            return failed.value.status

        assert status_of(client.host_anchor, T([0, 0, 1]), anchor_id="cup") == "not_placed"  # the map: frame 1?
        world.place("phone", 1, T([10, 0, 0]))
        cup = client.host_anchor(T([0, 0, 1]), anchor_id="cup")
        assert status_of(client.host_anchor, T([0, 0, 1]), anchor_id="cup") == "conflict"
        assert client.resolve_anchor("cup") == cup
        assert status_of(client.resolve_anchor, "saucer") == "not_found"
        assert status_of(client.update_anchor, "cup", if_match="cup-0", payload=b"") == "conflict"
        send_poses(probe_bus, client, space, [(2, T([0, 0, 1]), None, 0)])
        world.place("phone", 2, T([10, 0, 1]))
        moved = client.update_anchor("cup", if_match=cup.etag, T_local_anchor=T([0, 0, 3]), payload=b"new",
                                     attributes={"a": "b"})
        _, request = world.requests[-1]
        assert request.frame_seq == 2 and np.allclose(pose_matrix(request.T_cam_anchor), T([0, 0, 2]), atol=1e-9)
        assert (moved.version, moved.payload, moved.attributes) == (2, b"new", {"a": "b"})
        assert np.allclose(moved.T_global_anchor, T([10, 0, 3]), atol=1e-9)
        assert client.anchors["cup"].version == 2
        assert status_of(client.host_anchor, T([0, 0, 1]), ttl_s=7200) == "invalid"  # the map's own limit
        assert status_of(client.host_anchor, T([0, 0, 1]), attributes={f"k{i}": "v" for i in range(40)}) == "invalid"
        client.host_anchor(T([0, 0, 1]))
        assert status_of(client.host_anchor, T([0, 0, 1])) == "quota"
        assert sorted(a.anchor_id for a in client.list_anchors()) == ["cup", "made-1"]
        assert status_of(client.delete_anchor, "cup", if_match=cup.etag) == "conflict"
        client.delete_anchor("cup", if_match=moved.etag)
        assert "cup" not in client.anchors and removed == [("cup", "deleted")]
        assert status_of(client.delete_anchor, "cup") == "not_found"
        assert wait_until(lambda: world.requests and len(client.anchors) == 1, 1.0)
        assert removed == [("cup", "deleted")]  # the stream's removal after the answer's: told once

        world.hold = True  # a global map that does not answer
        assert status_of(client.resolve_anchor, "cup", timeout_s=0.3) == "timeout"
        world.release()
    with connected(gateway, "sdk-nomap") as client:
        assert status_of(client.list_anchors) == "unavailable"


def test_requests_from_many_threads_and_the_busy_limit(gateway, probe_bus, global_map):
    space = "sdk-threads"
    world = global_map(space)
    with connected(gateway, space) as client:
        send_poses(probe_bus, client, space, [(1, T([0, 0, 0]), None, 0)])
        world.place("phone", 1, T([0, 0, 0]))
        ids: list[str] = []
        errors: list[BaseException] = []

        def host(worker: int) -> None:
            try:
                for i in range(3):
                    ids.append(client.host_anchor(T([worker, i, 1]), payload=bytes([worker, i])).anchor_id)
            except BaseException as exc:  # reported below
                errors.append(exc)

        threads = [threading.Thread(target=host, args=(w,)) for w in range(6)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(10)
        assert errors == [] and len(set(ids)) == 18
        assert wait_until(lambda: set(client.anchors) == set(ids), 2.0)

        world.hold = True
        statuses: list[str] = []

        def resolve() -> None:
            try:
                client.resolve_anchor("nope", timeout_s=5)
            except AnchorError as exc:
                statuses.append(exc.status)

        waiting = [threading.Thread(target=resolve) for _ in range(8)]
        for thread in waiting:
            thread.start()
        assert wait_until(lambda: len(world.held) == 8, 2.0)
        with pytest.raises(AnchorError) as busy:
            client.resolve_anchor("nope")
        assert busy.value.status == "busy"
        world.release()
        for thread in waiting:
            thread.join(5)
        assert statuses == ["not_found"] * 8


def test_a_gateway_that_says_no_version_is_version_1(gateway):
    with connected(gateway, "sdk-v1", protocols=(1,)) as client:
        assert "protocol" not in client.welcome and client.protocol == 1
        assert not client.wait_anchors_synced(0.1) and client.anchors == {}
        with pytest.raises(AnchorError) as refused:
            client.host_anchor_at(1, np.eye(4))
        assert refused.value.status == "unsupported"


def test_anchor_json_is_checked():
    good = {"anchor_id": "cup", "T_global_anchor": {"position_m": [1, 2, 3], "quat_wxyz": [1, 0, 0, 0]},
            "payload_b64": "AAE=", "attributes": {"k": "v"}, "version": 3}
    anchor = Anchor.from_json(good)
    assert anchor.payload == b"\x00\x01" and anchor.version == 3
    assert np.allclose(anchor.T_global_anchor[:3, 3], [1, 2, 3]) and anchor == Anchor.from_json(dict(good))
    for bad in ({**good, "payload_b64": "%%"}, {k: v for k, v in good.items() if k != "anchor_id"},
                {**good, "T_global_anchor": {"position_m": [1, 2], "quat_wxyz": [1, 0, 0, 0]}}):
        with pytest.raises(WireError, match="malformed"):
            Anchor.from_json(bad)
    with pytest.raises(ValueError):
        pose_json(np.full((4, 4), np.nan))


def test_a_request_cut_off_by_a_newer_connection_fails_at_once(gateway, global_map):
    space = "sdk-cut"
    world = global_map(space)
    world.hold = True
    reply = testing.registration_reply(gateway, space, "phone")
    first = DeviceClient(reply).connect()
    failures: list[BaseException] = []
    waiting = threading.Thread(target=lambda: failures.append(pytest.raises(ConnectionFailed, first.list_anchors)))
    try:
        waiting.start()
        assert wait_until(lambda: len(world.held) >= 2, 2.0)  # its snapshot and its list
        started = time.monotonic()
        with DeviceClient(reply) as second:  # the same device again: the first is closed 4409
            waiting.join(3.0)
            assert not waiting.is_alive() and time.monotonic() - started < 2.0
            assert failures[0].value.code == 4409
            world.release()  # the old connection's answer is not the new one's
            assert second.wait_anchors_synced(3.0) and second.anchors == {}
    finally:
        first.close()
