"""The global map on a real Zenoh router: keyframes of two devices and anchors in, held map by map; a malformed
payload and invalid messages counted (also over gRPC Stats) while the service carries on."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from arcoord.common import keys
from arcoord.common.bus import open_session, reliable_publisher
from arcoord.common.control import configure, stats, wait_healthy
from arcoord.common.errors import SettingsError
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import set_pose
from arcoord.common.settings import load_settings
from arcoord.globalmap.service import main
from arcoord.globalmap.settings import GlobalMapSettings
from arcoord.globalmap.store import KeyframeStore, MapKey

SPACE = "lab-gm"
DESCRIPTOR_BYTES = 32


def keyframe_message(device: str, engine: str, epoch: int, keyframe_id: int, n: int = 4) -> bus_pb2.Keyframe:
    rng = np.random.default_rng(keyframe_id)
    descriptors = rng.integers(0, 256, n * DESCRIPTOR_BYTES, dtype=np.uint8).tobytes()
    message = bus_pb2.Keyframe(
        engine=engine, map_epoch=epoch, keyframe_id=keyframe_id, descriptors=descriptors,
        descriptor_bytes=DESCRIPTOR_BYTES, fx_px=458.0, fy_px=457.0, cx_px=367.0, cy_px=248.0,
    )
    message.header.space, message.header.device, message.header.frame_seq = SPACE, device, 10 * keyframe_id
    message.header.capture_stamp_ns = 1_000_000 * keyframe_id
    T = np.eye(4)
    T[:3, 3] = (0.1 * keyframe_id, 0.0, 1.0)
    set_pose(message.T_local_cam, T)
    for i, (x, y) in enumerate(rng.uniform(0, 640, (n, 2))):
        message.keypoints.add(x_px=x, y_px=y, octave=i % 3, angle_deg=10.0 * i, landmark_id=100 + i if i < 2 else -1)
    for i in range(2):
        landmark = message.landmarks.add(id=100 + i)
        landmark.position_local_m.x, landmark.position_local_m.z = float(i), 3.0
    return message


def anchor_message(anchor_id: str, x: float) -> bus_pb2.Anchor:
    anchor = bus_pb2.Anchor(space=SPACE, anchor_id=anchor_id, created_by="phone-a", created_stamp_ns=7)
    anchor.attributes["model"] = "cube"
    T = np.eye(4)
    T[:3, 3] = (x, 0.0, 0.0)
    set_pose(anchor.T_global_anchor, T)
    return anchor


def wait_for(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def value(values, name: str, **labels) -> float:
    text = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    return values.get(f"{name}{{{text}}}", 0.0)


def test_keyframes_and_anchors_of_two_devices_over_the_bus(bus_client):
    settings = GlobalMapSettings(space=SPACE, bus=bus_client, grpc_port=free_port(), max_keyframes_per_map=3)
    store = KeyframeStore()
    stop = threading.Event()
    runner = threading.Thread(target=main, args=(settings, stop), kwargs={"store": store})
    runner.start()
    address = f"127.0.0.1:{settings.grpc_port}"
    try:
        wait_healthy(address, timeout_s=10)  # SERVING once subscribed
        with open_session(bus_client) as devices:
            a_orb = reliable_publisher(devices, keys.keyframe(SPACE, "phone-a", "orbslam3-mono"))
            b_orb = reliable_publisher(devices, keys.keyframe(SPACE, "phone-b", "orbslam3-mono"))
            other_space = reliable_publisher(devices, keys.keyframe("elsewhere", "phone-c", "orbslam3-mono"))
            time.sleep(0.5)
            for i in range(5):  # phone-a, epoch 0: five keyframes, two of them evicted
                a_orb.put(keyframe_message("phone-a", "orbslam3-mono", 0, i).SerializeToString())
            a_orb.put(keyframe_message("phone-a", "orbslam3-mono", 1, 0).SerializeToString())  # reset: epoch 1
            for i in range(2):
                b_orb.put(keyframe_message("phone-b", "orbslam3-mono", 0, 50 + i).SerializeToString())
            other_space.put(keyframe_message("phone-c", "orbslam3-mono", 0, 1).SerializeToString())  # not ours
            b_orb.put(b"\xff\xff\xffnot a protobuf")  # malformed
            wrong = keyframe_message("phone-a", "orbslam3-mono", 0, 9)  # phone-a's keyframe on phone-b's key
            b_orb.put(wrong.SerializeToString())
            broken = keyframe_message("phone-b", "orbslam3-mono", 0, 60)
            broken.descriptors = broken.descriptors[:-1]
            b_orb.put(broken.SerializeToString())
            b_orb.put(keyframe_message("phone-b", "orbslam3-mono", 0, 52).SerializeToString())  # still heard
            for key_id, anchor_id in (("table", "table"), ("lamp", "chair")):  # the second one's key disagrees
                anchor = anchor_message(anchor_id, 1.5).SerializeToString()
                reliable_publisher(devices, keys.anchor(SPACE, key_id)).put(anchor)

            def settled() -> bool:
                return store.summary().keyframes == 3 + 1 + 3 and store.summary().anchors == 1 and value(
                    stats(address).values, "arcoord_globalmap_rejected_total", space=SPACE, reason="anchor_mismatch")

            assert wait_for(settled), store.summary()

        assert store.maps() == [MapKey("phone-a", "orbslam3-mono", 0), MapKey("phone-a", "orbslam3-mono", 1),
                                MapKey("phone-b", "orbslam3-mono", 0)]  # fmt: skip
        assert [k.keyframe_id for k in store.keyframes(("phone-a", "orbslam3-mono", 0))] == [2, 3, 4]
        assert [k.keyframe_id for k in store.keyframes(("phone-b", "orbslam3-mono", 0))] == [50, 51, 52]
        kf = store.keyframes(("phone-b", "orbslam3-mono", 0))[0]
        assert len(kf) == 4 and kf.descriptors.shape == (4, DESCRIPTOR_BYTES) and kf.frame_seq == 500
        assert kf.landmark_ids.tolist() == [100, 101, -1, -1] and sorted(kf.landmark_positions_local_m) == [100, 101]
        np.testing.assert_allclose(kf.T_local_cam[:3, 3], (5.0, 0.0, 1.0), atol=1e-12)
        assert store.latest_epoch("phone-a", "orbslam3-mono") == 1
        anchor = store.anchors()["table"]
        assert anchor.created_by == "phone-a" and anchor.attributes == {"model": "cube"}
        np.testing.assert_allclose(anchor.T_global_anchor[:3, 3], (1.5, 0.0, 0.0))

        reply = stats(address)
        assert (reply.service, reply.space, reply.device) == ("globalmap", SPACE, "")
        values = reply.values
        for reason in ("bad_keyframe", "device_mismatch", "bad_descriptors", "anchor_mismatch"):
            assert value(values, "arcoord_globalmap_rejected_total", space=SPACE, reason=reason) == 1, reason
        orb = {"space": SPACE, "engine": "orbslam3-mono"}
        assert value(values, "arcoord_globalmap_keyframes_total", device="phone-a", **orb) == 6
        assert value(values, "arcoord_globalmap_keyframes_total", device="phone-b", **orb) == 3
        assert value(values, "arcoord_globalmap_keyframes_evicted_total", device="phone-a", **orb) == 2
        assert value(values, "arcoord_globalmap_maps", space=SPACE) == 3
        assert value(values, "arcoord_globalmap_keyframes_held", space=SPACE) == 7
        assert value(values, "arcoord_globalmap_anchors", space=SPACE) == 1

        # Configure: the bound only (checked); lowering it trims the maps now.
        assert not configure(address, {"max_keyframes_per_map": "0"}).applied
        assert not configure(address, {"max_keyframes_per_map": "many"}).applied
        assert not configure(address, {"engines": "x"}).applied
        reply = configure(address, {"max_keyframes_per_map": "2"})
        assert reply.applied and reply.params["max_keyframes_per_map"] == "2"
        assert store.summary().keyframes == 2 + 1 + 2
        values = stats(address).values
        assert value(values, "arcoord_globalmap_keyframes_evicted_total", device="phone-b", **orb) == 1
        assert value(values, "arcoord_globalmap_keyframes_held", space=SPACE) == 5
        wait_healthy(address, timeout_s=2)  # still SERVING after all of it
    finally:
        stop.set()
        runner.join(timeout=10)
    assert not runner.is_alive()


def test_settings_are_checked(monkeypatch):
    monkeypatch.setenv("ARCOORD_SPACE", "demo")
    settings = load_settings(GlobalMapSettings)
    assert (settings.space, settings.max_keyframes_per_map, settings.grpc_port) == ("demo", 2000, 0)
    assert not hasattr(settings, "device")
    with pytest.raises(SettingsError, match="ARCOORD_SPACE"):
        load_settings(GlobalMapSettings, space="a/b")
    with pytest.raises(SettingsError, match="ARCOORD_MAX_KEYFRAMES_PER_MAP"):
        load_settings(GlobalMapSettings, space="demo", max_keyframes_per_map=0)


def test_the_space_wide_keyframe_key():
    from arcoord.common.errors import KeyExprError

    assert keys.keyframes_of_space("demo") == "arcoord/demo/*/keyframe/*"
    with pytest.raises(KeyExprError):
        keys.keyframes_of_space("de*mo")
