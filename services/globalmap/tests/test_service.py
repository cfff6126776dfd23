"""The global map on a real Zenoh router: keyframes and engine poses of two devices in, alignments, anchors and
late-join answers out, the GlobalMap gRPC service, bad input counted, and a restart from its SQLite file."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest
import zenoh

from arcoord.common import keys
from arcoord.common.bus import open_session
from arcoord.common.control import stats, wait_healthy
from arcoord.common.errors import SettingsError
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2, control_pb2, control_pb2_grpc
from arcoord.common.poses import pose_matrix, set_pose
from arcoord.common.settings import load_settings
from arcoord.globalmap.graph import pose_difference
from arcoord.globalmap.service import main
from arcoord.globalmap.settings import GlobalMapSettings
from arcoord.globalmap.testing import WalkingDevice, engine_pose_message, keyframe_message, yaw_shift

SPACE = "lab-gm"
DT = 0.25


def wait_for(condition, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def settled(stub, timeout_s: float = 20.0):
    """The map's Status once it has taken in everything sent: two readings 0.5 s apart agree."""
    previous = stub.Status(control_pb2.SpaceStatusRequest())
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.5)
        status = stub.Status(control_pb2.SpaceStatusRequest())
        if (status.keyframes, status.constraints, status.anchors) == (previous.keyframes, previous.constraints,
                                                                      previous.anchors):  # fmt: skip
            return status
        previous = status
    raise AssertionError("the global map did not settle")


def value(values, name: str, **labels) -> float:
    text = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    return values.get(f"{name}{{{text}}}", 0.0)


class Running:
    """The service's ``main`` in a thread (no signals), stopped on exit."""

    def __init__(self, settings: GlobalMapSettings):
        self.settings, self.stop = settings, threading.Event()
        self.thread = threading.Thread(target=main, args=(settings, self.stop))
        self.address = f"127.0.0.1:{settings.grpc_port}"

    def __enter__(self):
        self.thread.start()
        wait_healthy(self.address, timeout_s=20)
        self.channel = grpc.insecure_channel(self.address)
        self.stub = control_pb2_grpc.GlobalMapStub(self.channel)
        return self

    def __exit__(self, *exc):
        self.channel.close()
        self.stop.set()
        self.thread.join(timeout=20)
        assert not self.thread.is_alive()


def stream(session, devices, seconds, start_s=0.0, speed=4.0):
    for i in range(int(seconds / DT)):
        t = start_s + i * DT
        frame = int(round(t / DT))
        for d in devices:
            pose = engine_pose_message(SPACE, d.name, d.engine, d.epoch, frame, d.T_local_body(t))
            session.put(keys.engine_pose(SPACE, d.name, d.engine), pose.SerializeToString())
            kf = d.keyframe(t, frame_seq=frame, stamp_ns=int(t * 1e9))
            session.put(keys.keyframe(SPACE, d.name, d.engine),
                        keyframe_message(kf, SPACE, d.name, d.engine, d.epoch).SerializeToString())  # fmt: skip
        time.sleep(DT / speed)


def request(session, device: str, **fields) -> bus_pb2.AnchorReply:
    message = bus_pb2.AnchorRequest(space=SPACE, device=device, **fields)
    replies = list(session.get(keys.anchor_request(SPACE, device), payload=message.SerializeToString(), timeout=10))
    assert len(replies) == 1
    return bus_pb2.AnchorReply.FromString(replies[0].ok.payload.to_bytes())


@pytest.fixture
def settings(bus_client, tmp_path, world_vocabulary_path):
    return GlobalMapSettings(space=SPACE, bus=bus_client, grpc_port=free_port(), vocabulary=world_vocabulary_path,
                             store_path=tmp_path / "globalmap.sqlite", store_key="s" * 32)  # fmt: skip


def test_the_space_is_aligned_and_its_anchors_served_over_the_bus_and_grpc(settings, bus_client, world):
    a = WalkingDevice("phone-a", world, np.eye(4), seed=1)
    b = WalkingDevice("phone-b", world, yaw_shift(0.7, [1.0, -0.5, 0.0]), phase=0.3, seed=2)
    alignments: list[bus_pb2.Alignment] = []
    anchor_samples: list = []
    with Running(settings) as gm, open_session(bus_client) as bus:
        bus.declare_subscriber(keys.alignments_of_space(SPACE),
                               lambda s: alignments.append(bus_pb2.Alignment.FromString(s.payload.to_bytes())))
        def on_anchor(s) -> None:
            attachment = s.attachment.to_bytes() if s.attachment else b""
            anchor_samples.append((s.kind, str(s.key_expr), s.payload.to_bytes(), attachment))

        bus.declare_subscriber(keys.anchors(SPACE), on_anchor)
        time.sleep(0.5)
        stream(bus, [a, b], 8.0)
        assert wait_for(lambda: any(x.device == "phone-b" and x.valid for x in alignments))
        last = [x for x in alignments if x.device == "phone-b"][-1]
        off_m, off_deg = pose_difference(pose_matrix(last.T_global_local), b.T_world_local)
        assert off_m < 0.03 and off_deg < 1.0 and last.via == "match" and last.engine == "vio" and last.scale == 1.0
        # a late joiner asks: one reply per map of that device
        replies = [bus_pb2.Alignment.FromString(r.ok.payload.to_bytes())
                   for r in bus.get(keys.alignments_of_device(SPACE, "phone-b"), timeout=5)]  # fmt: skip
        assert [(x.device, x.valid) for x in replies] == [("phone-b", True)]
        # anchors through the device side of the bus: hosted at b's camera, seen, resolved, deleted
        T = np.eye(4)
        T[:3, 3] = (0.0, 0.0, 1.5)
        T_cam_anchor = bus_pb2.Pose()
        set_pose(T_cam_anchor, T)
        reply = request(bus, "phone-b", op=bus_pb2.ANCHOR_OP_HOST, anchor_id="cup", frame_seq=30,
                        T_cam_anchor=T_cam_anchor, payload=b"{}")  # fmt: skip
        assert reply.status == bus_pb2.ANCHOR_STATUS_OK and reply.anchors[0].created_by == "phone-b"
        true = b.T_world_cam(30 * DT) @ T
        assert pose_difference(pose_matrix(reply.anchors[0].T_global_anchor), true)[0] < 0.03
        assert wait_for(lambda: any(kind == zenoh.SampleKind.PUT and key == keys.anchor(SPACE, "cup")
                                    for kind, key, *_ in anchor_samples))  # fmt: skip
        snapshot = list(bus.get(keys.anchors(SPACE), timeout=5))
        assert [str(r.ok.key_expr) for r in snapshot] == [keys.anchor(SPACE, "cup")]
        assert request(bus, "phone-a", op=bus_pb2.ANCHOR_OP_RESOLVE, anchor_id="cup").anchors[0].anchor_id == "cup"
        assert request(bus, "phone-a", op=bus_pb2.ANCHOR_OP_RESOLVE, anchor_id="lamp").status == \
            bus_pb2.ANCHOR_STATUS_NOT_FOUND
        # the admin API's side: gRPC
        status = gm.stub.Status(control_pb2.SpaceStatusRequest(), timeout=10)
        assert status.frame_fixed and status.frame_device == "phone-a" and status.anchors == 1
        assert {(m.device, m.aligned) for m in status.maps} == {("phone-a", True), ("phone-b", True)}
        assert status.constraints > 0 and status.keyframes > 0
        constraints = gm.stub.Constraints(control_pb2.ConstraintsRequest(), timeout=10).constraints
        assert constraints and all(c.kind in ("match", "tie", "link") for c in constraints)
        admin = bus_pb2.AnchorRequest(op=bus_pb2.ANCHOR_OP_DELETE, anchor_id="cup")
        assert gm.stub.Anchors(admin, timeout=10).status == bus_pb2.ANCHOR_STATUS_OK
        assert wait_for(lambda: any(kind == zenoh.SampleKind.DELETE and att == b"deleted"
                                    for kind, _, _, att in anchor_samples))  # fmt: skip
        # bad input: counted, the service carries on
        bus.put(keys.keyframe(SPACE, "phone-b", "vio"), b"\xff\xffnot a keyframe")
        wrong = keyframe_message(a.keyframe(1.0), SPACE, "phone-a", "vio", 0)
        bus.put(keys.keyframe(SPACE, "phone-b", "vio"), wrong.SerializeToString())  # a's keyframe on b's key
        bad = keyframe_message(a.keyframe(1.0), SPACE, "phone-a", "vio", 0)
        bad.descriptors = bad.descriptors[:-1]
        bus.put(keys.keyframe(SPACE, "phone-a", "vio"), bad.SerializeToString())
        assert request(bus, "phone-a", op=bus_pb2.ANCHOR_OP_HOST, frame_seq=1).status == bus_pb2.ANCHOR_STATUS_INVALID

        def counted():
            values = stats(gm.address).values
            return all(value(values, "arcoord_globalmap_rejected_total", space=SPACE, reason=r) == 1
                       for r in ("bad_keyframe", "device_mismatch", "bad_descriptors"))  # fmt: skip

        assert wait_for(counted)
        forgot = gm.stub.ForgetDevice(control_pb2.ForgetDeviceRequest(device="phone-a"), timeout=30)
        assert forgot.keyframes_removed > 0 and forgot.constraints_removed > 0
        assert not any(m.device == "phone-a" for m in gm.stub.Status(control_pb2.SpaceStatusRequest()).maps)
        wait_healthy(gm.address, timeout_s=2)


def test_a_restarted_global_map_keeps_its_space(settings, bus_client, world):
    a = WalkingDevice("phone-a", world, np.eye(4), seed=1)
    b = WalkingDevice("phone-b", world, yaw_shift(0.7, [1.0, -0.5, 0.0]), phase=0.3, seed=2)
    with Running(settings) as gm, open_session(bus_client) as bus:
        time.sleep(0.5)
        stream(bus, [a, b], 8.0)
        assert wait_for(lambda: {m.device for m in gm.stub.Status(control_pb2.SpaceStatusRequest()).maps
                                 if m.aligned} == {"phone-a", "phone-b"})  # fmt: skip
        T = np.eye(4)
        admin = bus_pb2.AnchorRequest(op=bus_pb2.ANCHOR_OP_HOST, anchor_id="table", ttl_s=600)
        T[:3, 3] = (1.0, 0.5, 0.8)
        set_pose(admin.T_global_anchor, T)
        assert gm.stub.Anchors(admin, timeout=10).status == bus_pb2.ANCHOR_STATUS_OK
        before = settled(gm.stub)  # a keyframe still queued would be saved after this reading
    with Running(settings) as gm, open_session(bus_client) as bus:
        after = gm.stub.Status(control_pb2.SpaceStatusRequest())
        assert (after.keyframes, after.constraints, after.anchors) == (before.keyframes, before.constraints, 1)
        assert {m.device for m in after.maps if m.aligned} == {"phone-a", "phone-b"}
        replies = list(bus.get(keys.anchors(SPACE), timeout=5))
        anchor = bus_pb2.Anchor.FromString(replies[0].ok.payload.to_bytes())
        assert anchor.anchor_id == "table" and pose_difference(pose_matrix(anchor.T_global_anchor), T)[0] < 5e-3
        assert wait_for(lambda: list(bus.get(keys.alignments_of_device(SPACE, "phone-b"), timeout=2)))


def test_settings_are_checked(monkeypatch):
    monkeypatch.setenv("ARCOORD_SPACE", "demo")
    settings = load_settings(GlobalMapSettings)
    assert (settings.space, settings.max_keyframes_per_map, settings.grpc_port) == ("demo", 2000, 0)
    assert settings.store_path is None and settings.retrieval == "auto" and settings.max_anchors == 10_000
    assert not hasattr(settings, "device")
    for field, bad in (("space", "a/b"), ("max_keyframes_per_map", 0), ("store_key", "short"),
                       ("max_anchors", 10_001), ("retrieval", "nope"), ("anchor_ttl_s", 0)):  # fmt: skip
        with pytest.raises(SettingsError, match=f"ARCOORD_{field.upper()}"):
            load_settings(GlobalMapSettings, **{"space": "demo", field: bad})


def test_the_map_keys():
    from arcoord.common.errors import KeyExprError

    assert keys.keyframes_of_space("demo") == "arcoord/demo/*/keyframe/*"
    assert keys.alignments_of_device("demo", "p1") == "arcoord/demo/map/alignment/p1/*/*"
    assert keys.parse_alignment_key(keys.alignment("demo", "p1", "vio", 3)) == ("demo", "p1", "vio", 3)
    assert keys.anchor_request("demo", "p1") == "arcoord/demo/map/anchor_request/p1"
    with pytest.raises(KeyExprError):
        keys.keyframes_of_space("de*mo")
    with pytest.raises(KeyExprError):
        keys.engine_pose("demo", "map", "vio")  # "map" is the global map's chunk, never a device


def test_no_image_bytes_can_reach_the_global_map(settings, bus_client):
    """Whatever the global map listens to is pixel-free: none of its key expressions meets a device's frames,
    video or IMU, whatever the device's name."""
    from arcoord.globalmap.service import GlobalMapModule

    with open_session(bus_client) as session:
        module = GlobalMapModule(session, settings)
        try:
            declared = [zenoh.KeyExpr(str(d.key_expr)) for d in module._declared]
            for device in ("phone-a", "x", "keyframe"):
                for private in (keys.frame(SPACE, device), keys.video(SPACE, device), keys.imu(SPACE, device)):
                    assert not any(k.intersects(zenoh.KeyExpr(private)) for k in declared), (private, declared)
            assert any(k.intersects(zenoh.KeyExpr(keys.keyframe(SPACE, "phone-a", "vio"))) for k in declared)
        finally:
            module.close()
