"""A simulated phone: streams a EuRoC folder to a gateway in real time and collects the poses it gets back.

Each frame is sent at its capture time: the sequence's stamps are mapped onto the device clock
(``capture = t0 + (stamp - first stamp)``), the image is H.264-encoded with ``H264Encoder``, and the
IMU samples since the previous frame (mapped the same way) travel with it. The device clock may be
offset and drift (``DeviceClock``), which the gateway has to estimate.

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
            "duration_s": round(self.duration_s, 3), "latency": self.latency_summary(),
            "device_clock": {"offset_ns": self.clock_offset_ns, "drift_ppm": self.clock_drift_ppm},
        }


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
) -> StreamResult:
    """Stream ``sequence`` to the gateway of ``registration`` (the orchestrator's reply) and collect the poses.

    After the last frame, waits up to ``pose_timeout_s`` for outstanding poses. ``stop`` ends early.
    ``after_frame(frame_seq)`` is called once each frame is sent, before the next one: a benchmark's
    lockstep waits there for every engine's pose (frames then go out at the camera rate at most).
    """
    seq = sequence if isinstance(sequence, EurocSequence) else read_euroc(sequence)
    end = len(seq) if max_frames is None else min(len(seq), start_frame + max_frames)
    if not 0 <= start_frame < end:
        raise DatasetError(f"{seq.root}: no frames to stream from {start_frame} (of {len(seq)})")
    clock = clock or DeviceClock()
    camera = seq.camera
    settings = encoder or EncoderSettings(width=camera.width, height=camera.height, rate_hz=camera.rate_hz,
                                          keyint=max(1, min(30, round(camera.rate_hz))))
    h264 = H264Encoder(settings)
    stamps = seq.frame_stamps_ns
    frame_period_ns = int(np.median(np.diff(stamps))) if len(stamps) > 1 else int(1e9 / camera.rate_hz)
    records: dict[int, FrameRecord] = {}
    done = threading.Event()
    lock = threading.Lock()

    def on_pose(received: ReceivedPose) -> None:
        with lock:
            record = records.get(received.frame_seq)
            if record is None or record.pose is not None:
                return
            record.pose, record.pose_arrival_ns = received.selected_pose, received.arrival_device_ns
            if len(records) == end - start_frame and all(r.pose is not None for r in records.values()):
                done.set()

    stream = {"width": settings.width, "height": settings.height, "rate_hz": settings.rate_hz}
    client = DeviceClient(
        registration, clock=clock, on_pose=on_pose, on_keyframe_request=lambda _reason: h264.force_keyframe(),
        stream=stream,
    )
    started = time.monotonic()
    with client:
        t0_dev = clock.now_ns() + LEAD_IN_NS
        first = int(stamps[start_frame])

        def to_device(stamp_ns):
            return t0_dev + (np.asarray(stamp_ns, dtype=np.int64) - first)

        previous_stamp = first - frame_period_ns
        image = seq.image(start_frame)
        for i in range(start_frame, end):
            if stop is not None and stop.is_set():
                break
            stamp_ns = int(stamps[i])
            capture_ns = int(to_device(stamp_ns))
            imu = seq.imu_between(previous_stamp, stamp_ns)
            samples = wire.imu_array(to_device(imu.stamps_ns), imu.gyro_rad_s, imu.accel_m_s2)
            clock.sleep_until(capture_ns)
            encoded = h264.encode(image)
            encoded_ns = clock.now_ns()
            frame_seq = i - start_frame
            with lock:
                records[frame_seq] = FrameRecord(
                    frame_seq, stamp_ns, capture_ns, encoded_ns, 0, len(encoded.access_unit), encoded.keyframe,
                    len(samples),
                )
            sent_ns = client.send_frame(frame_seq, capture_ns, encoded.access_unit, encoded.keyframe, samples,
                                        encoded_ns)
            records[frame_seq].sent_ns = sent_ns
            previous_stamp = stamp_ns
            if after_frame is not None:
                after_frame(frame_seq)
            if i + 1 < end:
                image = seq.image(i + 1)  # read ahead, while waiting for the next capture time
        if not done.is_set():
            done.wait(pose_timeout_s)
        keyframe_requests = client.stats.keyframe_requests
        welcome = dict(client.welcome or {})
    h264.close()
    with lock:
        frames = [records[k] for k in sorted(records)]
    result = StreamResult(
        device=client.host, frames=frames, clock_offset_ns=clock.offset_ns, clock_drift_ppm=clock.drift_ppm,
        keyframe_requests=keyframe_requests, duration_s=time.monotonic() - started, gateway_welcome=welcome,
    )
    if tum_path is not None:
        result.write_tum(tum_path)
    log.info("%s: %d frames sent, %d poses back", result.device, result.frames_sent, result.poses_received)
    return result
