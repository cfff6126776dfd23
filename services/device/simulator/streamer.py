"""A simulated phone: streams a EuRoC folder to a gateway in real time and collects the poses it gets back.

Each frame is sent at its capture time: the sequence's stamps are mapped onto the device clock
(``capture = t0 + (stamp - first stamp)``), the image is H.264-encoded with ``H264Encoder``, and the
IMU samples since the previous frame (mapped the same way) travel with it. The device clock may be
offset and drift (``DeviceClock``), which the gateway has to estimate.

Across a gateway restart or a network change the device's ``DeviceClient`` reconnects by itself: the frames
captured meanwhile are dropped (counted), the first one after it is an IDR.

The result holds, per frame, the device stamps (capture, encoded, sent, pose arrival), the returned
``SelectedPose`` with its full trace, and the end-to-end latency; its trajectory is stamped with the
sequence's own stamps, so it compares with the sequence's ground truth directly.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arcoord.common import wire
from arcoord.common.datasets.euroc import EurocSequence, read_euroc
from arcoord.common.errors import DatasetError
from arcoord.common.pb import bus_pb2
from arcoord.common.trajectory import Trajectory, write_tum
from arcoord.device.sdk.client import DeviceClient, DeviceClock, ReceivedPose
from arcoord.device.sdk.encoder import EncoderSettings, H264Encoder

log = logging.getLogger(__name__)

LEAD_IN_NS = 100_000_000  # the first frame's capture is this far after streaming starts


@dataclass
class FrameRecord:
    """One frame as the device saw it (device clock, ns) and the pose that came back for it."""

    frame_seq: int
    sequence_stamp_ns: int  # the frame's stamp in the EuRoC folder
    capture_ns: int
    encoded_ns: int
    sent_ns: int
    access_unit_bytes: int
    keyframe: bool
    imu_samples: int
    pose: bus_pb2.SelectedPose | None = None
    pose_arrival_ns: int | None = None

    @property
    def latency_ns(self) -> int | None:
        """Capture to pose arrival, on the device clock (None without a pose)."""
        return None if self.pose_arrival_ns is None else self.pose_arrival_ns - self.capture_ns

    def stages_ms(self) -> list[tuple[str, str, float]]:
        """(from hop, to hop, ms) of consecutive trace hops stamped on the same clock (host)."""
        if self.pose is None:
            return []
        hops = list(self.pose.header.trace)
        return [
            (f"{a.service}:{a.event}", f"{b.service}:{b.event}", (b.stamp_ns - a.stamp_ns) / 1e6)
            for a, b in zip(hops, hops[1:])
            if a.host == b.host
        ]


@dataclass
class StreamResult:
    device: str
    frames: list[FrameRecord]
    clock_offset_ns: int
    clock_drift_ppm: float
    keyframe_requests: int = 0
    duration_s: float = 0.0
    gateway_welcome: dict = field(default_factory=dict)
    reconnects: int = 0  # the session went on over a new connection (a gateway restart, a network change)
    frames_dropped: int = 0  # frames captured while between connections: not sent

    @property
    def frames_sent(self) -> int:
        return len(self.frames)

    @property
    def poses_received(self) -> int:
        return sum(1 for f in self.frames if f.pose is not None)

    @property
    def latencies_ms(self) -> np.ndarray:
        return np.array([f.latency_ns / 1e6 for f in self.frames if f.latency_ns is not None])

    def latency_summary(self) -> dict[str, float]:
        ms = self.latencies_ms
        if not ms.size:
            return {}
        p50, p95, p99 = np.percentile(ms, [50, 95, 99])
        return {"mean_ms": float(ms.mean()), "p50_ms": float(p50), "p95_ms": float(p95), "p99_ms": float(p99),
                "max_ms": float(ms.max())}

    def stage_summary(self) -> dict[str, dict[str, float]]:
        """Median and p95 ms of each stage (pair of consecutive hops on one clock) over the frames."""
        stages: dict[str, list[float]] = {}
        for record in self.frames:
            for a, b, ms in record.stages_ms():
                stages.setdefault(f"{a} -> {b}", []).append(ms)
        return {k: {"p50_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)), "n": len(v)}
                for k, v in stages.items()}

    def trajectory(self, local: bool = True) -> Trajectory:
        """The valid returned poses (T_local_cam, or T_global_cam), at the sequence's stamps."""
        stamps, positions, quats = [], [], []
        for record in self.frames:
            pose = record.pose
            if pose is None or not pose.pose_valid or (not local and not pose.global_valid):
                continue
            p = pose.T_local_cam if local else pose.T_global_cam
            stamps.append(record.sequence_stamp_ns)
            positions.append([p.position_m.x, p.position_m.y, p.position_m.z])
            quats.append([p.qw, p.qx, p.qy, p.qz])
        return Trajectory(np.array(stamps, np.int64), np.reshape(positions, (-1, 3)), np.reshape(quats, (-1, 4)))

    def write_tum(self, path: str | Path, local: bool = True) -> Path:
        path = Path(path)
        write_tum(path, self.trajectory(local))
        return path

    def summary(self) -> dict:
        return {
            "device": self.device, "frames_sent": self.frames_sent, "poses_received": self.poses_received,
            "valid_poses": len(self.trajectory()), "keyframe_requests": self.keyframe_requests,
            "reconnects": self.reconnects, "frames_dropped": self.frames_dropped,
            "duration_s": round(self.duration_s, 3), "latency": self.latency_summary(),
            "device_clock": {"offset_ns": self.clock_offset_ns, "drift_ppm": self.clock_drift_ppm},
        }


class DeviceStreamer:
    """One simulated device's session, a frame at a time: ``send(i)`` encodes frame ``i`` and sends it with its IMU
    at its capture time on the device clock (``pace``) or at once; the poses that come back are recorded.

    A context manager (the device's ``DeviceClient``). ``stream_sequence`` paces it through a whole sequence; a
    benchmark can step several at once in one shared clock (``start_ns``: when the sequence's first frame is
    captured, on the device clock).
    """

    def __init__(self, registration, sequence: EurocSequence | str | Path, clock: DeviceClock | None = None,
                 encoder: EncoderSettings | None = None, on_pose: Callable[[ReceivedPose], None] | None = None,
                 start_frame: int = 0, **client_options):  # fmt: skip
        self.sequence = sequence if isinstance(sequence, EurocSequence) else read_euroc(sequence)
        self.clock = clock or DeviceClock()
        camera = self.sequence.camera
        self.settings = encoder or EncoderSettings(width=camera.width, height=camera.height, rate_hz=camera.rate_hz,
                                                   keyint=max(1, min(30, round(camera.rate_hz))))  # fmt: skip
        self.h264 = H264Encoder(self.settings)
        stamps = self.sequence.frame_stamps_ns
        self.frame_period_ns = int(np.median(np.diff(stamps))) if len(stamps) > 1 else int(1e9 / camera.rate_hz)
        self.start_frame = start_frame
        self.records: dict[int, FrameRecord] = {}
        self.lock = threading.Lock()
        self.arrived = threading.Condition(self.lock)
        self._on_pose = on_pose
        self._previous_stamp: int | None = None
        self.start_ns: int | None = None
        stream = {"width": self.settings.width, "height": self.settings.height, "rate_hz": self.settings.rate_hz}
        self.client = DeviceClient(registration, clock=self.clock, on_pose=self._pose,
                                   on_keyframe_request=lambda _reason: self.h264.force_keyframe(), stream=stream,
                                   **client_options)  # fmt: skip

    def __enter__(self) -> DeviceStreamer:
        self.client.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.client.close()
        self.h264.close()

    def _pose(self, received: ReceivedPose) -> None:
        with self.arrived:
            record = self.records.get(received.frame_seq)
            if record is not None and record.pose is None:
                record.pose, record.pose_arrival_ns = received.selected_pose, received.arrival_device_ns
            self.arrived.notify_all()
        if self._on_pose is not None:
            self._on_pose(received)

    @property
    def lap_frames(self) -> int:
        """Frames of one walk through the sequence (from ``start_frame``)."""
        return len(self.sequence) - self.start_frame

    def capture_ns(self, i: int, lap: int = 0) -> int:
        """Frame ``i``'s capture time on the device clock (in walk ``lap`` through the sequence)."""
        if self.start_ns is None:
            self.start_ns = self.clock.now_ns() + LEAD_IN_NS
        stamps = self.sequence.frame_stamps_ns
        lap_ns = int(stamps[-1]) - int(stamps[self.start_frame]) + self.frame_period_ns
        return int(self.start_ns + lap * lap_ns + (int(stamps[i]) - int(stamps[self.start_frame])))

    def send(self, i: int, pace: bool = True, lap: int = 0) -> int:
        """Encode and send frame ``i`` (after waiting for its capture time with ``pace``); its frame_seq.

        ``lap``: the walk through the sequence this is, for a device that walks it again and again (a soak): its
        frames go on numbering and in time; the camera jumps back to the start, as if carried there unseen."""
        seq = self.sequence
        stamps = seq.frame_stamps_ns
        stamp_ns = int(stamps[i])
        capture_ns = self.capture_ns(i, lap)
        previous = self._previous_stamp
        if previous is None or previous >= stamp_ns:  # the first frame, or of a new lap: its own period's IMU
            previous = stamp_ns - self.frame_period_ns
        imu = seq.imu_between(previous, stamp_ns)
        offset = capture_ns - stamp_ns
        samples = wire.imu_array(np.asarray(imu.stamps_ns, np.int64) + offset, imu.gyro_rad_s, imu.accel_m_s2)
        image = seq.image(i)
        if pace:
            self.clock.sleep_until(capture_ns)
        encoded = self.h264.encode(image)
        encoded_ns = self.clock.now_ns()
        frame_seq = lap * self.lap_frames + i - self.start_frame
        with self.lock:
            self.records[frame_seq] = FrameRecord(frame_seq, stamp_ns, capture_ns, encoded_ns, 0,
                                                  len(encoded.access_unit), encoded.keyframe, len(samples))  # fmt: skip
        sent_ns = self.client.send_frame(frame_seq, capture_ns, encoded.access_unit, encoded.keyframe, samples,
                                         encoded_ns)  # fmt: skip
        self.records[frame_seq].sent_ns = sent_ns
        self._previous_stamp = stamp_ns
        return frame_seq

    def wait_pose(self, frame_seq: int, timeout_s: float) -> bool:
        """Wait until frame ``frame_seq``'s pose came back (False after ``timeout_s``)."""
        with self.arrived:
            return self.arrived.wait_for(lambda: (r := self.records.get(frame_seq)) is not None and r.pose is not None,
                                         timeout_s)  # fmt: skip

    def result(self, duration_s: float = 0.0) -> StreamResult:
        with self.lock:
            frames = [self.records[k] for k in sorted(self.records)]
        return StreamResult(
            device=self.client.host, frames=frames, clock_offset_ns=self.clock.offset_ns,
            clock_drift_ppm=self.clock.drift_ppm, keyframe_requests=self.client.stats.keyframe_requests,
            duration_s=duration_s, gateway_welcome=dict(self.client.welcome or {}),
            reconnects=self.client.stats.reconnects, frames_dropped=self.client.stats.frames_dropped,
        )  # fmt: skip


def stream_sequence(
    registration,
    sequence: EurocSequence | str | Path,
    clock: DeviceClock | None = None,
    max_frames: int | None = None,
    start_frame: int = 0,
    encoder: EncoderSettings | None = None,
    pose_timeout_s: float = 2.0,
    tum_path: str | Path | None = None,
    stop: threading.Event | None = None,
    after_frame: Callable[[int], None] | None = None,
    ca_file: str | Path | None = None,
) -> StreamResult:
    """Stream ``sequence`` to the gateway of ``registration`` (the orchestrator's reply) and collect the poses.

    After the last frame, waits up to ``pose_timeout_s`` for outstanding poses. ``stop`` ends early.
    ``after_frame(frame_seq)`` is called once each frame is sent, before the next one: a benchmark's
    lockstep waits there for every engine's pose (frames then go out at the camera rate at most). ``ca_file``
    verifies a ``wss://`` gateway (None: the system's trust).
    """
    seq = sequence if isinstance(sequence, EurocSequence) else read_euroc(sequence)
    end = len(seq) if max_frames is None else min(len(seq), start_frame + max_frames)
    if not 0 <= start_frame < end:
        raise DatasetError(f"{seq.root}: no frames to stream from {start_frame} (of {len(seq)})")
    started = time.monotonic()
    with DeviceStreamer(registration, seq, clock, encoder, start_frame=start_frame, ca_file=ca_file) as streamer:
        for i in range(start_frame, end):
            if stop is not None and stop.is_set():
                break
            frame_seq = streamer.send(i)
            if after_frame is not None:
                after_frame(frame_seq)
        streamer.wait_pose(end - 1 - start_frame, pose_timeout_s)
        with streamer.arrived:
            streamer.arrived.wait_for(lambda: all(r.pose is not None for r in streamer.records.values()),
                                      pose_timeout_s)  # fmt: skip
        result = streamer.result(time.monotonic() - started)
    if tum_path is not None:
        result.write_tum(tum_path)
    log.info("%s: %d frames sent, %d poses back", result.device, result.frames_sent, result.poses_received)
    return result
