"""The simulator streams a rendered EuRoC folder through a real gateway to a stand-in pipeline on the bus
(it answers every VideoPacket with a SelectedPose) and gets every pose back, with stamps and trace."""

from __future__ import annotations

import json
import threading

import httpx
import numpy as np
import pytest

from arcoord.common import keys
from arcoord.common.bus import client_settings
from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.pb import bus_pb2
from arcoord.common.telemetry import stamp
from arcoord.common.trajectory import read_tum
from arcoord.device.sdk import DeviceClock
from arcoord.device.simulator import stream_sequence
from arcoord.device.simulator.__main__ import main as simulator_main
from arcoord.gateway import testing
from arcoord.orchestrator.testing import ADMIN_TOKEN, static_orchestrator


class EchoPipeline:
    """Stands in for decoder + engine + selector: a pose per video packet (x = frame_seq cm), an IDR request
    at frame ``ask_keyframe_at``; records the IMU it sees."""

    def __init__(self, session, space: str, device: str, ask_keyframe_at: int | None = None):
        self.imu_stamps: list[int] = []
        self.headers: list = []
        self.ask_keyframe_at = ask_keyframe_at
        self._lock = threading.Lock()
        self._poses = session.declare_publisher(keys.selected_pose(space, device))
        self._requests = session.declare_publisher(keys.keyframe_request(space, device))
        self._subscribers = [
            session.declare_subscriber(keys.video(space, device), self._on_video),
            session.declare_subscriber(keys.imu(space, device), self._on_imu),
        ]

    def _on_imu(self, sample) -> None:
        with self._lock:
            self.imu_stamps.extend(s.stamp_ns for s in bus_pb2.ImuBatch.FromString(sample.payload.to_bytes()).samples)

    def _on_video(self, sample) -> None:
        packet = bus_pb2.VideoPacket.FromString(sample.payload.to_bytes())
        stamp(packet.header, "echo", "received")
        pose = bus_pb2.SelectedPose(header=packet.header, source="echo", pose_valid=True)
        pose.T_local_cam.position_m.x = packet.header.frame_seq / 100
        pose.T_local_cam.qw = 1.0
        stamp(pose.header, "echo", "published")
        self._poses.put(pose.SerializeToString())
        with self._lock:
            self.headers.append(packet.header)
        if packet.header.frame_seq == self.ask_keyframe_at:
            request = bus_pb2.KeyframeRequest(header=packet.header, reason="test")
            self._requests.put(request.SerializeToString())

    def close(self) -> None:
        for s in self._subscribers:
            s.undeclare()
        self._poses.undeclare()
        self._requests.undeclare()


@pytest.fixture
def echo(pipeline_bus):
    made = []

    def make(space, device, **kwargs):
        made.append(EchoPipeline(pipeline_bus, space, device, **kwargs))
        return made[-1]

    yield make
    for e in made:
        e.close()


def test_a_sequence_streams_in_real_time_and_every_pose_comes_back(gateway, echo, short_sequence, tmp_path):
    sequence = read_euroc(short_sequence)
    n = 45  # 1.5 s of it
    pipeline = echo("sim", "walker", ask_keyframe_at=10)
    clock = DeviceClock(offset_ns=250_000_000, drift_ppm=50.0)
    reply = testing.registration_reply(gateway, "sim", "walker")
    result = stream_sequence(reply, sequence, clock=clock, max_frames=n, tum_path=tmp_path / "walk.txt")

    assert result.frames_sent == n and result.poses_received == n
    stamps = sequence.frame_stamps_ns[:n]
    captures = np.array([f.capture_ns for f in result.frames])
    assert np.array_equal(captures - captures[0], stamps - stamps[0])  # real time, on the device clock
    for f in result.frames:
        assert f.capture_ns <= f.encoded_ns <= f.sent_ns < f.pose_arrival_ns
        assert f.pose.header.frame_seq == f.frame_seq and f.pose.source == "echo"
        assert f.encoded_ns - f.capture_ns < 100_000_000 and 0 < f.latency_ns < 500_000_000
        assert [(h.service, h.event) for h in f.pose.header.trace] == [
            ("device", "capture"), ("device", "encoded"), ("device", "sent"), ("gateway", "received"),
            ("gateway", "reassembled"), ("gateway", "published"), ("echo", "received"), ("echo", "published"),
            ("gateway", "pose_received"), ("gateway", "pose_sent"), ("device", "pose_arrived"),
        ]
    summary = result.summary()
    assert summary["frames_sent"] == n and summary["latency"]["p50_ms"] > 0
    assert "gateway:received -> gateway:reassembled" in result.stage_summary()

    # the gateway's clock model put every capture on its own clock
    late = [h for h in pipeline.headers if h.frame_seq > 15]
    assert late and all(abs(h.capture_server_ns - clock.to_monotonic(h.capture_stamp_ns)) < 3_000_000 for h in late)

    # every IMU sample of the streamed span arrived once, on the device clock
    period = int(np.median(np.diff(stamps)))
    expected = sequence.imu_between(int(stamps[0]) - period, int(stamps[-1])).stamps_ns
    assert pipeline.imu_stamps == (expected - stamps[0] + captures[0]).tolist()

    # the pipeline's IDR request made the encoder put one in soon after frame 10 (keyint 30)
    assert result.keyframe_requests == 1
    assert any(f.keyframe for f in result.frames[11:16])

    # the trajectory comes back at the sequence's stamps
    tum = read_tum(tmp_path / "walk.txt")
    assert np.array_equal(tum.stamps_ns, stamps)
    assert np.allclose(tum.positions_m[:, 0], np.arange(n) / 100)


def test_a_sequence_streams_on_across_a_gateway_restart(gateway_bus, bus_endpoint, echo, short_sequence):
    sequence = read_euroc(short_sequence)
    echo("sim", "restarted")
    with testing.RestartableGateway(gateway_bus, bus_endpoint) as gateways:
        restarted = threading.Event()

        def restart_at(frame_seq: int) -> None:
            if frame_seq == 20:
                gateways.stop()  # 1012 to the device; frames go on being captured
                threading.Timer(0.3, lambda: (gateways.start(), restarted.set())).start()

        result = stream_sequence(gateways.reply("sim", "restarted"), sequence, max_frames=75, after_frame=restart_at)
        assert restarted.wait(5.0)
    assert result.reconnects == 1 and result.frames_dropped >= 5, result.summary()
    after = [f for f in result.frames if f.frame_seq > 20 and f.pose is not None]
    # an IDR first (or right after a frame encoded before the welcome came): a decoder can start at once
    assert after and any(f.keyframe for f in after[:2])
    assert all(f.pose is not None for f in result.frames if f.frame_seq >= after[0].frame_seq)


def test_the_command_line_streams_with_a_saved_registration(gateway, echo, short_sequence, tmp_path, capsys):
    echo("sim", "cli")
    registration = tmp_path / "reply.json"
    registration.write_text(json.dumps(testing.registration_reply(gateway, "sim", "cli")))
    code = simulator_main([str(short_sequence), "--registration", str(registration), "--frames", "8",
                           "--clock-offset-ms", "-40", "--clock-drift-ppm", "20", "--tum", str(tmp_path / "t.txt"),
                           "--json", str(tmp_path / "summary.json")])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames_sent"] == 8 and summary["poses_received"] == 8
    assert summary["device_clock"] == {"offset_ns": -40_000_000, "drift_ppm": 20.0}
    assert len(read_tum(tmp_path / "t.txt")) == 8
    assert simulator_main([str(tmp_path / "nowhere"), "--registration", str(registration)]) == 1


def test_the_command_line_registers_at_the_api_with_the_admin_token(gateway, bus_endpoint, echo, short_sequence,
                                                                     tmp_path, monkeypatch, capsys):
    """--api registers at the real orchestrator API with the token of $ARCOORD_ADMIN_TOKEN or --admin-token."""
    echo("sim", "api")
    with static_orchestrator("sim", "api", token_secret=testing.TEST_SECRET, gateway_udp_port=gateway.udp_port,
                             gateway_ws_url=gateway.ws_url, bus=client_settings(bus_endpoint)) as (runner, _):
        argv = [str(short_sequence), "--api", runner.url, "--space", "sim", "--device", "api", "--frames", "4",
                "--json", str(tmp_path / "summary.json")]
        monkeypatch.delenv("ARCOORD_ADMIN_TOKEN", raising=False)
        assert simulator_main(argv) == 1
        assert "refused (401)" in capsys.readouterr().err

        monkeypatch.setenv("ARCOORD_ADMIN_TOKEN", ADMIN_TOKEN)
        assert simulator_main(argv) == 0
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["frames_sent"] == 4 and summary["poses_received"] == 4

        headers = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        assert httpx.get(f"{runner.url}/v1/devices/sim/api", headers=headers).status_code == 404  # unregistered
        assert simulator_main([*argv, "--admin-token", "wrong"]) == 1  # the option wins over the variable
        assert "sent a wrong or revoked key" in capsys.readouterr().err
        monkeypatch.delenv("ARCOORD_ADMIN_TOKEN")
        assert simulator_main([*argv, "--admin-token", ADMIN_TOKEN, "--keep"]) == 0
        assert httpx.get(f"{runner.url}/v1/devices/sim/api", headers=headers).status_code == 200  # --keep kept it
        assert httpx.delete(f"{runner.url}/v1/devices/sim/api", headers=headers).status_code == 204


def test_the_command_line_registers_over_https_and_streams_over_wss_with_its_ca(
    gateway_bus, bus_endpoint, echo, short_sequence, tmp_path, monkeypatch, capsys
):
    from arcoord.common.testpki import make_pki

    pki = make_pki(tmp_path / "pki")
    echo("sim", "tls")
    monkeypatch.setenv("ARCOORD_ADMIN_TOKEN", ADMIN_TOKEN)
    monkeypatch.delenv("ARCOORD_CA_FILE", raising=False)
    tls = dict(tls_cert=pki.cert_file, tls_key=pki.key_file)
    with testing.running_gateway(gateway_bus, bus_endpoint, admissions=False, **tls) as gateway, \
            static_orchestrator("sim", "tls", token_secret=testing.TEST_SECRET, gateway_udp_port=gateway.udp_port,
                                gateway_ws_url=gateway.ws_url, bus=client_settings(bus_endpoint), **tls) as (runner, _):
        argv = [str(short_sequence), "--api", runner.url, "--space", "sim", "--device", "tls", "--frames", "4",
                "--json", str(tmp_path / "summary.json")]
        assert runner.url.startswith("https://") and gateway.ws_url.startswith("wss://")
        assert simulator_main(argv) == 1  # the system's trust does not know the test CA
        assert "CERTIFICATE_VERIFY_FAILED" in capsys.readouterr().err
        assert simulator_main([*argv, "--ca-file", str(pki.ca_file)]) == 0
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["frames_sent"] == 4 and summary["poses_received"] == 4
        monkeypatch.setenv("ARCOORD_CA_FILE", str(pki.ca_file))  # or by the variable
        assert simulator_main(argv) == 0
