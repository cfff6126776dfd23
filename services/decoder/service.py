"""The decoder's module wrapper: subscriptions, the decoding thread, publishing, metrics.

Zenoh callbacks only parse and queue (IMU batches go straight into the ``ImuSync``); one worker
thread decodes in stream order and publishes each ``Frame`` (pixels, blur, IMU slice) and its
pixel-free ``FrameMeta``. The gateway publishes a frame's IMU batch before its access unit, but Zenoh
runs the callbacks of different subscribers on different threads, so the video can overtake its IMU:
before slicing the IMU of frame k the worker waits (at most ``imu_wait_ms``) for the batch of frame k.
Frames go through Zenoh shared memory when the bus settings allow it, so a co-located engine gets
them without a copy through the socket.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
import zenoh
from prometheus_client import Counter, Gauge, Histogram

from arcoord.common import keys
from arcoord.common.bus import parse, realtime_publisher, reliable_publisher
from arcoord.common.errors import ArcoordError, BusError
from arcoord.common.pb import bus_pb2
from arcoord.common.service import run_module
from arcoord.common.telemetry import RateLimitedLog, stamp
from arcoord.decoder.decode import DecodeError, H264Decoder, ImuSync, RefusedError, blur_laplacian_var
from arcoord.decoder.settings import DecoderSettings

log = logging.getLogger(__name__)

SERVICE = "decoder"
_LABELS = ("space", "device")
ACCESS_UNITS = Counter("arcoord_decoder_access_units_total", "Access units received", _LABELS)
CORRUPT = Counter("arcoord_decoder_corrupt_total", "Access units that did not decode (corrupt)", _LABELS)
SKIPPED = Counter("arcoord_decoder_skipped_total", "Access units skipped while waiting for an IDR", _LABELS)
OVERFLOW = Counter("arcoord_decoder_queue_overflow_total", "Access units dropped because decoding fell behind", _LABELS)
REJECTED = Counter(
    "arcoord_decoder_rejected_total",
    "Messages or frames rejected (declared_size, bad_sps: refused before decoding)",
    (*_LABELS, "reason"),
)
FRAMES = Counter("arcoord_decoder_frames_total", "Frames published", _LABELS)
KEYFRAME_REQUESTS = Counter("arcoord_decoder_keyframe_requests_total", "Keyframe requests published", _LABELS)
IMU_SAMPLES = Counter("arcoord_decoder_imu_samples_total", "IMU samples buffered", _LABELS)
IMU_LATE = Counter("arcoord_decoder_imu_late_total", "IMU samples dropped: their frame was already out", _LABELS)
IMU_WAIT_TIMEOUTS = Counter(
    "arcoord_decoder_imu_wait_timeouts_total", "Frames published before their IMU batch came", _LABELS
)
SHM_FALLBACK = Counter(
    "arcoord_decoder_shm_fallback_total", "Frames sent as plain bytes because shared memory was full", _LABELS
)
QUEUE_DEPTH = Gauge("arcoord_decoder_queue_depth", "Access units waiting to be decoded", _LABELS)
DECODE_MS = Histogram(
    "arcoord_decoder_decode_ms",
    "Decode time of one access unit (ms)",
    _LABELS,
    buckets=(0.5, 1, 2, 3, 4, 5, 7.5, 10, 15, 20, 30, 50, 100),
)

_RESYNC = object()  # queued after an overflow: the stream has a gap, decoding restarts at the next IDR


class ShmFramePublisher:
    """Puts payloads through Zenoh shared memory (a pool sized on the first payload), else as bytes."""

    POOL_FRAMES = 16  # payloads in flight the pool holds (subscribers release them as they finish)

    def __init__(self, publisher: zenoh.Publisher, shared_memory: bool, on_fallback=None):
        self._publisher = publisher
        self._enabled = shared_memory
        self._provider = None
        self._on_fallback = on_fallback or (lambda: None)

    def put(self, payload: bytes) -> bool:
        """Publish ``payload``; return whether it went through shared memory."""
        if self._enabled:
            try:
                import zenoh.shm as shm

                if self._provider is None:
                    self._provider = shm.ShmProvider.default_backend(max(8 << 20, self.POOL_FRAMES * len(payload)))
                buffer = self._provider.alloc(len(payload), shm.GarbageCollect())
                buffer[:] = payload
                self._publisher.put(buffer)
                return True
            except (zenoh.ZError, ImportError, AttributeError) as exc:
                if self._provider is None:  # no shared memory on this host: stop trying
                    log.warning("Zenoh shared memory unavailable (%s): frames go as plain bytes", exc)
                    self._enabled = False
                self._on_fallback()
        self._publisher.put(payload)
        return False


class DecoderModule:
    """Decodes one device's video and publishes its frames; ``close()`` stops it."""

    def __init__(self, session: zenoh.Session, settings: DecoderSettings):
        self.settings = settings
        space, device = settings.space, settings.device
        labels = {"space": space, "device": device}
        self._m_access_units = ACCESS_UNITS.labels(**labels)
        self._m_corrupt = CORRUPT.labels(**labels)
        self._m_skipped = SKIPPED.labels(**labels)
        self._m_overflow = OVERFLOW.labels(**labels)
        self._m_frames = FRAMES.labels(**labels)
        self._m_keyframe_requests = KEYFRAME_REQUESTS.labels(**labels)
        self._m_imu = IMU_SAMPLES.labels(**labels)
        self._m_imu_late = IMU_LATE.labels(**labels)
        self._m_imu_wait_timeouts = IMU_WAIT_TIMEOUTS.labels(**labels)
        self._m_queue = QUEUE_DEPTH.labels(**labels)
        self._m_decode_ms = DECODE_MS.labels(**labels)
        self._labels = labels
        self._warn = RateLimitedLog(log)

        self.keyframe_request_interval_s = float(settings.keyframe_request_interval_s)
        self._frame_size = settings.frame_size
        self._max_frame_pixels = settings.max_frame_pixels
        self._decoder = self._new_decoder()
        self._imu = ImuSync(settings.timeshift_cam_imu_ns)
        self._late_reported = 0
        self._nonfinite_reported = 0
        self._imu_wait_s = max(float(settings.imu_wait_ms), 0.0) * 1e-3
        self._imu_cond = threading.Condition()
        self._imu_frame_seq: int | None = None  # frame_seq of the last IMU batch received
        self._imu_arrival_s = -float("inf")
        self._last_request_s = -float("inf")
        self._queue: queue.Queue = queue.Queue(maxsize=max(int(settings.queue_access_units), 1))
        self._stop = threading.Event()

        self._frame_pub = ShmFramePublisher(
            realtime_publisher(session, keys.frame(space, device)),
            settings.bus.shared_memory,
            on_fallback=SHM_FALLBACK.labels(**labels).inc,
        )
        self._meta_pub = realtime_publisher(session, keys.frame_meta(space, device))
        self._request_pub = reliable_publisher(session, keys.keyframe_request(space, device))
        self._thread = threading.Thread(target=self._run, name=f"decoder-{device}", daemon=True)
        self._thread.start()
        self._subscribers = [
            session.declare_subscriber(keys.imu(space, device), self._on_imu),
            session.declare_subscriber(keys.video(space, device), self._on_video),
        ]

    # -- control -------------------------------------------------------------------------------

    @staticmethod
    def params(settings: DecoderSettings) -> dict[str, str]:
        """What ``configure`` may change at run time, with its start value."""
        return {"keyframe_request_interval_s": str(settings.keyframe_request_interval_s)}

    def configure(self, changes: dict[str, str]) -> None:
        if "keyframe_request_interval_s" in changes:
            value = float(changes["keyframe_request_interval_s"])  # ValueError refuses the change
            if not value >= 0:
                raise ValueError("keyframe_request_interval_s must be >= 0")
            self.keyframe_request_interval_s = value

    # -- Zenoh callbacks (must return quickly) ------------------------------------------------

    def _on_imu(self, sample: zenoh.Sample) -> None:
        try:
            batch = parse(bus_pb2.ImuBatch, sample)
        except BusError as exc:
            self._reject("bad_imu", "%s", exc)
            return
        n = len(batch.samples)
        if not n:
            return
        stamps = np.fromiter((s.stamp_ns for s in batch.samples), np.int64, n)
        gyro = np.array([(s.gyro_rad_s.x, s.gyro_rad_s.y, s.gyro_rad_s.z) for s in batch.samples])
        accel = np.array([(s.accel_m_s2.x, s.accel_m_s2.y, s.accel_m_s2.z) for s in batch.samples])
        self._m_imu.inc(self._imu.add(stamps, gyro, accel))
        if self._imu.nonfinite > self._nonfinite_reported:
            dropped = self._imu.nonfinite - self._nonfinite_reported
            self._nonfinite_reported = self._imu.nonfinite
            REJECTED.labels(**self._labels, reason="imu_nonfinite").inc(dropped)
            self._warn.warning("imu_nonfinite", "frame %d: %d IMU samples with a non-finite value dropped",
                               batch.header.frame_seq, dropped)  # fmt: skip
        with self._imu_cond:
            self._imu_frame_seq = int(batch.header.frame_seq)
            self._imu_arrival_s = time.monotonic()
            self._imu_cond.notify_all()
        late = self._imu.late
        if late > self._late_reported:
            self._m_imu_late.inc(late - self._late_reported)
            self._late_reported = late

    def _on_video(self, sample: zenoh.Sample) -> None:
        try:
            packet = parse(bus_pb2.VideoPacket, sample)
        except BusError as exc:
            self._reject("bad_video", "%s", exc)
            return
        stamp(packet.header, SERVICE, "received")
        self._m_access_units.inc()
        try:
            self._queue.put_nowait(packet)
        except queue.Full:  # decoding fell behind: drop the backlog, restart at the next IDR
            dropped = 0
            try:
                while True:
                    self._queue.get_nowait()
                    dropped += 1
            except queue.Empty:
                pass
            self._m_overflow.inc(dropped + 1)
            self._warn.warning("overflow", "decoder behind by %d access units: dropped, resyncing", dropped + 1)
            self._queue.put_nowait(_RESYNC)
            self._queue.put_nowait(packet)  # decodable only if it is an IDR: the decoder checks
        self._m_queue.set(self._queue.qsize())

    def _new_decoder(self) -> H264Decoder:
        return H264Decoder(self._frame_size, self._max_frame_pixels)

    # -- decoding thread ------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            self._m_queue.set(self._queue.qsize())
            try:
                if item is _RESYNC:
                    self._decoder.close()
                    self._decoder = self._new_decoder()
                    self._request_keyframe(None, "decoder fell behind", force=True)
                else:
                    self._handle(item)
            except ArcoordError as exc:
                self._warn.warning("error", "frame not published: %s", exc)
            except Exception:  # a bug: keep decoding, but with the traceback once
                log.exception("decoder error")

    def _handle(self, packet: bus_pb2.VideoPacket) -> None:
        if packet.codec not in (bus_pb2.CODEC_H264, bus_pb2.CODEC_UNSPECIFIED):
            self._reject("codec", "codec %s is not H.264", bus_pb2.Codec.Name(packet.codec))
            return
        started = time.perf_counter()
        try:
            gray = self._decoder.decode(packet.access_unit)
        except RefusedError as exc:  # FFmpeg never saw it; a hostile or broken device waits for its next IDR
            self._reject(exc.reason, "frame %d refused before decoding: %s", packet.header.frame_seq, exc)
            self._request_keyframe(packet.header, "access unit refused")
            return
        except DecodeError as exc:
            self._m_corrupt.inc()
            self._warn.warning("corrupt", "frame %d: %s; waiting for the next IDR", packet.header.frame_seq, exc)
            self._request_keyframe(packet.header, "corrupt access unit", force=True)
            return
        if gray is None:
            self._m_skipped.inc()
            self._request_keyframe(packet.header, "waiting for an IDR")
            return
        self._m_decode_ms.observe(1e3 * (time.perf_counter() - started))
        height, width = gray.shape
        if self._frame_size is not None and (width, height) != self._frame_size:
            self._reject("size", "frame of %dx%d, expected %dx%d", width, height, *self._frame_size)
            return
        blur = blur_laplacian_var(gray)
        self._wait_for_imu(int(packet.header.frame_seq))
        imu = self._imu.take(packet.header.capture_stamp_ns)

        frame = bus_pb2.Frame(width=width, height=height, blur_laplacian_var=blur, keyframe=packet.keyframe)
        frame.header.CopyFrom(packet.header)
        stamp(frame.header, SERVICE, "decoded")
        for t_ns, g, a in zip(imu.stamps_ns.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()):
            s = frame.imu.add(stamp_ns=t_ns)
            s.gyro_rad_s.x, s.gyro_rad_s.y, s.gyro_rad_s.z = g
            s.accel_m_s2.x, s.accel_m_s2.y, s.accel_m_s2.z = a
        meta = bus_pb2.FrameMeta(width=width, height=height, blur_laplacian_var=blur, keyframe=packet.keyframe)
        meta.imu.extend(frame.imu)
        stamp(frame.header, SERVICE, "published")
        meta.header.CopyFrom(frame.header)
        frame.gray8 = gray.tobytes()
        self._frame_pub.put(frame.SerializeToString())
        self._meta_pub.put(meta.SerializeToString())
        self._m_frames.inc()

    def _wait_for_imu(self, frame_seq: int) -> None:
        """Let the IMU batch of ``frame_seq`` arrive if the device sends IMU at all (it may be a callback behind)."""
        with self._imu_cond:
            if self._imu_frame_seq is None or time.monotonic() - self._imu_arrival_s > 1.0:
                return  # no IMU from this device lately: nothing to wait for
            arrived = self._imu_cond.wait_for(
                lambda: self._imu_frame_seq >= frame_seq or self._imu_frame_seq < frame_seq - 1000, self._imu_wait_s
            )  # (a frame counter far behind means the device restarted its count)
        if not arrived:
            self._m_imu_wait_timeouts.inc()

    def _request_keyframe(self, header, reason: str, force: bool = False) -> None:
        now = time.monotonic()
        if now - self._last_request_s < self.keyframe_request_interval_s and not force:
            return
        self._last_request_s = now
        request = bus_pb2.KeyframeRequest(reason=reason)
        if header is not None:
            request.header.CopyFrom(header)
        request.header.space, request.header.device = self.settings.space, self.settings.device
        stamp(request.header, SERVICE, "published")
        self._request_pub.put(request.SerializeToString())
        self._m_keyframe_requests.inc()

    def _reject(self, reason: str, message: str, *args) -> None:
        REJECTED.labels(**self._labels, reason=reason).inc()
        self._warn.warning(reason, message, *args)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._decoder.close()


def warm() -> None:
    """What an idle pooled decoder does before it has a device (``arcoord.common.service.serve_pooled``): FFmpeg's
    H.264 decoder opened once, so its libraries are loaded."""
    import av

    av.CodecContext.create("h264", "r")


def main(settings: DecoderSettings, stop_event: threading.Event | None = None, control=None) -> None:
    """Run the decoder until SIGTERM/SIGINT, or until ``stop_event`` is set (in-process runs: no signals);
    ``control``: an assigned pooled process's control server."""
    run_module(SERVICE, settings, DecoderModule.params(settings), lambda s: DecoderModule(s, settings), stop_event,
               control=control)
