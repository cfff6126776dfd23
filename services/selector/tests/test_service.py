"""The selector on a real Zenoh router: engine poses in, the device's pose out with its whole trace."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from arcoord.common import keys
from arcoord.common.bus import open_session, realtime_publisher, reliable_publisher
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.control import configure, stats, wait_healthy
from arcoord.common.datasets.euroc import CameraCalibration, ImuCalibration
from arcoord.common.geometry import invert_transform, make_transform
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import pose_matrix, set_pose
from arcoord.common.settings import load_settings
from arcoord.common.telemetry import metric_values, stamp
from arcoord.decoder.testing import Inbox
from arcoord.selector.service import SelectorModule, main
from arcoord.selector.settings import SelectorSettings
from arcoord.selector.switching import SwitchSettings

SPACE = "lab"


def engine_pose(device: str, engine: str, seq: int, valid: bool = True) -> bus_pb2.EnginePose:
    state = bus_pb2.TRACKING_STATE_TRACKING if valid else bus_pb2.TRACKING_STATE_LOST
    pose = bus_pb2.EnginePose(engine=engine, map_epoch=2, pose_valid=valid, metric=True, processing_ms=20, state=state)
    pose.header.space, pose.header.device, pose.header.frame_seq = SPACE, device, seq
    pose.header.capture_stamp_ns, pose.header.capture_server_ns = 1_000_000 * seq, 2_000_000 * seq
    for service, event in (("device", "capture"), ("gateway", "published"), ("decoder", "published")):
        stamp(pose.header, service, event)
    stamp(pose.header, f"engine:{engine}", "published")
    if valid:
        T = np.eye(4)
        T[:3, 3] = (0.1 * seq, -0.2, 1.5)
        T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
        set_pose(pose.T_local_body, T)
    return pose


def test_the_engine_pose_is_forwarded_with_header_and_trace(bus_client):
    device = "phone-sel"
    T_body_cam = np.eye(4)
    T_body_cam[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    T_body_cam[:3, 3] = (0.02, -0.01, 0.005)
    calibration = DeviceCalibration(CameraCalibration(640, 480, 400.0, 400.0, 320.0, 240.0, T_body_cam=T_body_cam),
                                    ImuCalibration())  # fmt: skip
    settings = SelectorSettings(
        space=SPACE, device=device, bus=bus_client, engines="orbslam3-mono", calibration=calibration.to_json()
    )
    with open_session(bus_client) as engines, open_session(bus_client) as node, open_session(bus_client) as sink:
        out = Inbox(sink, keys.selected_pose(SPACE, device), bus_pb2.SelectedPose)
        module = SelectorModule(node, settings)
        mono = realtime_publisher(engines, keys.engine_pose(SPACE, device, "orbslam3-mono"))
        other = realtime_publisher(engines, keys.engine_pose(SPACE, device, "vio"))  # not in ARCOORD_ENGINES
        meta = realtime_publisher(engines, keys.frame_meta(SPACE, device))
        time.sleep(0.5)
        sent = []
        for seq in range(5):
            frame_meta = bus_pb2.FrameMeta(header=bus_pb2.Header(frame_seq=seq), blur_laplacian_var=50.0)
            meta.put(frame_meta.SerializeToString())
            other.put(engine_pose(device, "vio", seq).SerializeToString())
            pose = engine_pose(device, "orbslam3-mono", seq, valid=seq != 2)
            sent.append(pose)
            mono.put(pose.SerializeToString())
            time.sleep(0.02)
        got = out.quiet()
        module.close()

    assert [p.header.frame_seq for p in got] == list(range(5))
    for pose, selected in zip(sent, got):
        assert selected.source == "orbslam3-mono" and selected.pose_valid == pose.pose_valid
        assert selected.metric and selected.predicted_error_m == 0.0
        # no global map has placed the device: nothing in the space's frame, never placed
        assert not selected.global_valid and selected.alignment_version == 0 and selected.global_error_m == 0.0
        assert not selected.HasField("T_global_cam")
        assert selected.header.capture_stamp_ns == pose.header.capture_stamp_ns
        assert selected.header.capture_server_ns == pose.header.capture_server_ns
        assert [(h.service, h.event, h.stamp_ns) for h in selected.header.trace][: len(pose.header.trace)] == [
            (h.service, h.event, h.stamp_ns) for h in pose.header.trace
        ]
        assert [(h.service, h.event) for h in selected.header.trace][-2:] == [("selector", "received"),
                                                                             ("selector", "published")]  # fmt: skip
        if pose.pose_valid:
            T_local_cam = pose_matrix(pose.T_local_body) @ T_body_cam  # the device gets its camera's pose
            np.testing.assert_allclose(pose_matrix(selected.T_local_cam), T_local_cam, atol=1e-12)
    values = metric_values()
    labels = f'device="{device}",engine="orbslam3-mono",space="{SPACE}"'
    assert values[f"arcoord_selector_poses_received_total{{{labels}}}"] == 5
    assert values[f'arcoord_selector_frame_meta_received_total{{device="{device}",space="{SPACE}"}}'] == 5
    assert f'arcoord_selector_poses_received_total{{device="{device}",engine="vio",space="{SPACE}"}}' not in values


def counted(name: str, device: str, **labels: str) -> float:
    """A selector counter of ``device``, 0 before its first count."""
    text = ",".join(f'{k}="{v}"' for k, v in sorted({"device": device, "space": SPACE, **labels}.items()))
    return metric_values().get(f"arcoord_selector_{name}_total{{{text}}}", 0.0)


def wait_until(condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def alignment(device: str, engine: str, epoch: int, T_global_local: np.ndarray, version: int, valid: bool = True,
              sigma_m: float = 0.02) -> bus_pb2.Alignment:  # fmt: skip
    """An Alignment as the space's global map publishes it (and answers queries with)."""
    out = bus_pb2.Alignment(space=SPACE, device=device, engine=engine, map_epoch=epoch, scale=1.0, version=version,
                            valid=valid, sigma_m=sigma_m, sigma_deg=0.5, constraints=40, via="match")  # fmt: skip
    set_pose(out.T_global_local, T_global_local)
    return out


def T_global_body(seq: int) -> np.ndarray:
    """The device's true motion in the space (5 cm a frame, turning)."""
    c, s = np.cos(0.02 * seq), np.sin(0.02 * seq)
    return make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [0.05 * seq, 0.01 * seq, 1.2])


def test_the_global_pose_follows_the_global_maps_alignments(bus_client):
    """Forwarding one engine: the start-up query's answer places the device; a live update is slewed to, an epoch
    link carries the placement into a re-anchored map at once, another device's alignments and bad payloads are
    ignored, and a loss of placement invalidates the global pose: each change a new alignment version."""
    device, engine = "phone-global", "orbslam3-mono"
    T_body_cam = make_transform(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.02, 0.0, 0.0])
    calibration = DeviceCalibration(CameraCalibration(640, 480, 400.0, 400.0, 320.0, 240.0, T_body_cam=T_body_cam),
                                    ImuCalibration())  # fmt: skip
    settings = SelectorSettings(space=SPACE, device=device, bus=bus_client, engines=engine, selector_model="",
                                calibration=calibration.to_json())  # fmt: skip
    T_global_local2 = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [3.0, -2.0, 0.1])
    T_local2_local3 = make_transform(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [0.5, 0.5, 0.0])
    shift = make_transform(np.eye(3), [0.03, 0.0, 0.0])  # the global map's later correction of epoch 2: 3 cm
    queries = []

    def answer(query):  # the global map's documented behaviour: its current alignments, to whoever asks
        queries.append(str(query.key_expr))
        current = alignment(device, engine, 2, T_global_local2, version=1)
        query.reply(keys.alignment(SPACE, device, engine, 2), current.SerializeToString())

    def pose(seq: int, epoch: int) -> bus_pb2.EnginePose:
        out = bus_pb2.EnginePose(engine=engine, map_epoch=epoch, pose_valid=True, metric=True,
                                 state=bus_pb2.TRACKING_STATE_TRACKING)  # fmt: skip
        out.header.space, out.header.device, out.header.frame_seq = SPACE, device, seq
        T_local2_body = invert_transform(T_global_local2) @ T_global_body(seq)
        if epoch == 2:
            set_pose(out.T_local_body, T_local2_body)
        else:  # re-anchored: a new local frame, and the link to the old one on every pose
            set_pose(out.T_local_body, invert_transform(T_local2_local3) @ T_local2_body)
            out.epoch_link.previous_epoch = 2
            set_pose(out.epoch_link.T_previous_current, T_local2_local3)
            out.epoch_link.sigma_m, out.epoch_link.sigma_deg = 0.01, 0.1
        return out

    with open_session(bus_client) as engines, open_session(bus_client) as node, open_session(bus_client) as sink, \
            open_session(bus_client) as globalmap:  # fmt: skip
        queryable = globalmap.declare_queryable(keys.alignments_of_space(SPACE), answer)
        out = Inbox(sink, keys.selected_pose(SPACE, device), bus_pb2.SelectedPose)
        mine = reliable_publisher(globalmap, keys.alignment(SPACE, device, engine, 2))
        theirs = reliable_publisher(globalmap, keys.alignment(SPACE, "phone-other", engine, 2))
        poses = realtime_publisher(engines, keys.engine_pose(SPACE, device, engine))
        time.sleep(0.3)
        module = SelectorModule(node, settings)
        time.sleep(0.3)

        def play(frames, epoch):  # and wait for their selected poses: the next alignment comes after them
            for seq in frames:
                poses.put(pose(seq, epoch).SerializeToString())
                time.sleep(0.02)
            out.wait(frames[-1] + 1)

        def taken(count):
            wait_until(lambda: counted("alignments_received", device, engine=engine) == count)

        taken(1)  # the start-up query's answer
        play(range(0, 5), 2)
        mine.put(alignment(device, engine, 2, shift @ T_global_local2, version=2).SerializeToString())
        taken(2)
        play(range(5, 10), 2)
        play(range(10, 15), 3)  # ORB-SLAM3 re-anchored: the link places epoch 3 at once
        # not this device's: on its own key (never heard), on this device's key (rejected), and garbage
        theirs.put(alignment("phone-other", engine, 2, np.eye(4), version=9, valid=False).SerializeToString())
        mine.put(alignment("phone-other", engine, 2, np.eye(4), version=9, valid=False).SerializeToString())
        mine.put(b"\x08\x96\x01garbage")
        wait_until(lambda: counted("rejected", device, reason="bad_alignment") == 1)
        play(range(15, 18), 3)
        mine.put(alignment(device, engine, 2, T_global_local2, version=3, valid=False).SerializeToString())
        taken(3)
        play(range(18, 21), 3)
        got = out.quiet()
        module.close()
        queryable.undeclare()

    assert queries == [keys.alignments_of_device(SPACE, device)]  # asked once, at start
    assert [p.header.frame_seq for p in got] == list(range(21))
    assert all(p.pose_valid and p.source == engine for p in got)
    assert [p.alignment_version for p in got] == [1] * 5 + [2] * 5 + [3] * 8 + [4] * 3
    assert [p.global_valid for p in got] == [True] * 18 + [False] * 3
    for seq, p in enumerate(got[:18]):
        T_global_cam = pose_matrix(p.T_global_cam)
        # slewed toward the 3 cm correction at 1 cm a frame (from frame 5), then there, through the re-anchoring
        offset = make_transform(np.eye(3), [0.01 * min(max(seq - 4, 0), 3), 0.0, 0.0])
        np.testing.assert_allclose(T_global_cam, offset @ T_global_body(seq) @ T_body_cam, atol=1e-6)
        left_m = 0.03 - offset[0, 3] if seq >= 5 else 0.0
        sigma_m = 0.02 if seq < 10 else np.hypot(0.02, 0.01)  # epoch 3's through the link
        assert p.global_error_m == pytest.approx(sigma_m + left_m, abs=1e-6)
    assert all(not p.HasField("T_global_cam") and p.global_error_m == 0.0 for p in got[18:])
    # the query's answer, the update, the loss; not another device's (on its key: never heard) nor garbage
    assert counted("alignments_received", device, engine=engine) == 3
    for reason in ("alignment_of_another_device", "bad_alignment"):
        assert counted("rejected", device, reason=reason) == 1


def test_service_health_control_and_stats(bus_client):
    device = "phone-selctl"
    settings = SelectorSettings(space=SPACE, device=device, bus=bus_client, engines="a,b", grpc_port=free_port())
    assert settings.engine_names == ("a", "b")
    stop = threading.Event()
    runner = threading.Thread(target=main, args=(settings, stop))
    runner.start()
    try:
        address = f"127.0.0.1:{settings.grpc_port}"
        wait_healthy(address, timeout_s=10)
        refused = configure(address, {"engines": "a", "blend": "0.5"})
        assert not refused.applied and "blend" in refused.message and refused.params["engines"] == "a,b"
        assert not configure(address, {"engines": "a/../b"}).applied
        assert configure(address, {"engines": "b"}).params["engines"] == "b"
        reply = stats(address)
        assert (reply.service, reply.space, reply.device) == ("selector", SPACE, device) and reply.uptime_s > 0
    finally:
        stop.set()
        runner.join(timeout=10)
    assert not runner.is_alive()


def test_engine_names_are_checked():
    from arcoord.common.errors import SettingsError
    from arcoord.common.settings import load_settings

    with pytest.raises(SettingsError, match="ARCOORD_ENGINES"):
        load_settings(SelectorSettings, space=SPACE, device="d", engines="ok,not ok")


def test_the_learned_policy_runs_on_the_bus_with_the_frames_metadata(bus_client, blur_model):
    """ARCOORD_SELECTOR_MODEL set: the model's engines are read, blur decides, the output continues across the switch
    and carries the predicted error; placed by both engines' alignments, its global pose is the true one throughout."""
    from arcoord.selector.learned import LearnedPolicy
    from arcoord.selector.select import ForwardingPolicy
    from arcoord.selector.service import default_policy

    path, _ = blur_model
    device = "phone-learned"
    settings = SelectorSettings(space=SPACE, device=device, bus=bus_client, selector_model=str(path),
                                min_dwell_frames=5)  # fmt: skip
    # a model of other engines, or no model at the path: one clear line, and the device still gets poses
    assert isinstance(default_policy(settings.model_copy(update={"engines": "vio"})), ForwardingPolicy)
    assert isinstance(default_policy(settings.model_copy(update={"selector_model": str(path) + ".gone"})),
                      ForwardingPolicy)  # fmt: skip
    origins = {"a": np.eye(4), "b": np.eye(4)}
    origins["a"][:3, 3] = (3.0, 0.0, 0.0)
    with open_session(bus_client) as engines, open_session(bus_client) as node, open_session(bus_client) as sink:
        out = Inbox(sink, keys.selected_pose(SPACE, device), bus_pb2.SelectedPose)
        module = SelectorModule(node, settings)
        assert isinstance(module.policy, LearnedPolicy)
        pub = {e: realtime_publisher(engines, keys.engine_pose(SPACE, device, e)) for e in ("a", "b")}
        meta = realtime_publisher(engines, keys.frame_meta(SPACE, device))
        time.sleep(0.5)
        for engine, origin in origins.items():  # each engine's map where it truly sits (the poses' frame is global)
            aligned = alignment(device, engine, 2, invert_transform(origin), version=1, sigma_m=0.01)
            engines.put(keys.alignment(SPACE, device, engine, 2), aligned.SerializeToString())
        wait_until(lambda: all(counted("alignments_received", device, engine=e) == 1 for e in origins))
        for seq in range(40):
            frame_meta = bus_pb2.FrameMeta(blur_laplacian_var=1000.0 if seq < 20 else 100.0)
            frame_meta.header.frame_seq, frame_meta.header.capture_stamp_ns = seq, 1_000_000 * seq
            for i in range(5):  # the IMU since the last frame: at rest
                sample = frame_meta.imu.add(stamp_ns=1_000_000 * seq - 200_000 * (4 - i))
                sample.accel_m_s2.z = 9.81
            meta.put(frame_meta.SerializeToString())
            time.sleep(0.005)
            for engine in ("a", "b"):
                pose = engine_pose(device, engine, seq)
                set_pose(pose.T_local_body, origins[engine] @ pose_matrix(pose.T_local_body))
                pose.health.tracked_features, pose.health.inliers, pose.health.residual_px = 200, 150, 0.8
                pose.processing_ms = 5.0  # the health the model was trained on
                pub[engine].put(pose.SerializeToString())
            time.sleep(0.02)
        got = out.quiet()
        module.close()
    assert [p.header.frame_seq for p in got] == list(range(40))
    sources = [p.source for p in got]
    assert sources[:20] == ["a"] * 20 and sources[-1] == "b" and sources.count("b") >= 15
    assert all(p.pose_valid and p.predicted_error_m > 0 for p in got[1:])
    steps = np.diff([pose_matrix(p.T_local_cam)[:3, 3] for p in got], axis=0)
    np.testing.assert_allclose(steps, np.tile([0.1, 0.0, 0.0], (39, 1)), atol=1e-9)  # 10 cm a frame, no jump
    versions = [p.alignment_version for p in got]  # 2 once both engines answered a frame the output stood at
    assert all(p.global_valid for p in got) and set(versions) <= {1, 2} and versions == sorted(versions)
    for seq, p in enumerate(got):
        np.testing.assert_allclose(pose_matrix(p.T_global_cam)[:3, 3], (0.1 * seq, -0.2, 1.5), atol=1e-6)


def test_fusion_and_switching_settings_reach_the_learned_policy(blur_model, tmp_path):
    """ARCOORD_FUSE, ARCOORD_SWITCH_HYSTERESIS, ARCOORD_MIN_DWELL_FRAMES, ARCOORD_ANCHOR (on unless turned off); a
    model directory picks the model of the device's engines (in any order)."""
    import shutil

    from arcoord.selector.service import default_policy

    path, _ = blur_model
    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(path, folder / "a+b.pt")
    settings = load_settings(SelectorSettings, space=SPACE, device="d", engines="b,a", selector_model=str(folder),
                             fuse=True, switch_hysteresis=0.5, min_dwell_frames=3)  # fmt: skip
    policy = default_policy(settings)
    assert policy.engines == ("a", "b")
    assert policy.switcher.settings == SwitchSettings(0.5, 3, fuse=True, anchor=True)
    unanchored = default_policy(settings.model_copy(update={"anchor": False}))
    assert unanchored.switcher.settings == SwitchSettings(0.5, 3, fuse=True, anchor=False)


def test_the_shipped_model_is_the_default_where_one_reads_the_engines(monkeypatch, caplog):
    """No ARCOORD_SELECTOR_MODEL: the shipped model over the device's engines (in any order) runs the learned policy;
    an engine set no shipped model reads forwards with an info line, as does an empty setting or a machine with
    no shipped models."""
    import logging

    from arcoord.selector import settings as selector_settings
    from arcoord.selector.learned import LearnedPolicy
    from arcoord.selector.select import ForwardingPolicy
    from arcoord.selector.service import default_policy

    settings = load_settings(SelectorSettings, space=SPACE, device="d", engines="orbslam3-mono-inertial,vio")
    assert settings.selector_model == "shipped"
    policy = default_policy(settings)
    assert isinstance(policy, LearnedPolicy) and set(policy.engines) == {"vio", "orbslam3-mono-inertial"}
    assert policy.switcher.settings.anchor
    with caplog.at_level(logging.INFO, logger="arcoord.selector.service"):
        alone = default_policy(settings.model_copy(update={"engines": "orbslam3-mono-inertial"}))
    assert isinstance(alone, ForwardingPolicy) and alone.preference == ["orbslam3-mono-inertial"]
    (line,) = [r for r in caplog.records if "forwarding" in r.getMessage()]
    assert line.levelno == logging.INFO and "reads orbslam3-mono-inertial" in line.getMessage()
    assert isinstance(default_policy(settings.model_copy(update={"selector_model": ""})), ForwardingPolicy)
    monkeypatch.setattr(selector_settings, "SHIPPED_MODEL_DIRS", ())
    assert isinstance(default_policy(settings), ForwardingPolicy)


_nan_devices = itertools.count()


@pytest.mark.parametrize(
    "spoil",
    [
        lambda pose: setattr(pose.T_local_body.position_m, "x", float("nan")),
        lambda pose: setattr(pose.T_local_body, "qw", float("inf")),
        lambda pose: setattr(pose.health, "residual_px", float("nan")),
        lambda pose: setattr(pose, "state", -1199592450),  # proto3 parses it; the fuzzer found the traceback
        lambda pose: setattr(pose.T_local_body.position_m, "y", 1e300),  # finite, but its square overflows
    ],
    ids=["nan-position", "inf-quaternion", "nan-health", "unknown-state", "far-position"],
)
def test_a_non_finite_engine_pose_is_dropped_and_counted_and_the_next_one_served(bus_client, spoil, caplog):
    device = f"phone-nan-{next(_nan_devices)}"
    settings = SelectorSettings(space=SPACE, device=device, bus=bus_client, engines="vio", selector_model="")
    with open_session(bus_client) as engines, open_session(bus_client) as node, open_session(bus_client) as sink:
        out = Inbox(sink, keys.selected_pose(SPACE, device), bus_pb2.SelectedPose)
        module = SelectorModule(node, settings)
        vio = realtime_publisher(engines, keys.engine_pose(SPACE, device, "vio"))
        meta = realtime_publisher(engines, keys.frame_meta(SPACE, device))
        time.sleep(0.5)
        for seq in range(8):
            pose = engine_pose(device, "vio", seq)
            frame_meta = bus_pb2.FrameMeta(header=bus_pb2.Header(frame_seq=seq), blur_laplacian_var=50.0)
            if seq in (2, 3, 4):  # a burst of bad ones: one log line for all
                spoil(pose)
                frame_meta.blur_laplacian_var = float("nan")
            meta.put(frame_meta.SerializeToString())
            vio.put(pose.SerializeToString())
            time.sleep(0.02)
        got = out.quiet()
        module.close()
    assert [p.header.frame_seq for p in got] == [0, 1, 5, 6, 7]
    assert all(np.isfinite(pose_matrix(p.T_local_cam)).all() for p in got)
    assert counted("rejected", device, reason="bad_engine_pose") == 3
    assert counted("rejected", device, reason="bad_frame_meta") == 3
    assert not [r for r in caplog.records if r.exc_info]  # no traceback, for none of them
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len([m for m in warned if "pose of vio for frame 2" in m]) == 1  # one line for the burst
    assert not [m for m in warned if "frame 3" in m or "frame 4" in m]
