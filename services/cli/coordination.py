"""``arcoord bench coordination``: several devices of one scene through the real stack at once, scored as a space.

A scene is a folder with one EuRoC folder per device whose ground truths all lie in the scene's shared world
frame (what ``arcoord dataset synth --devices`` writes; ``scene.yaml`` optional). Every device streams through the
local stack (gateway, its decoder, engines and selector, and the space's global map) on the scene's shared clock:
a device that starts later in the scene starts later here.

* ``lockstep``: one frame at a time in shared-clock order, each waited for until its engines and selector answered
  (or ``--frame-timeout``): deterministic engines, nothing dropped;
* ``realtime``: every device at its camera rate on its own thread, as phones would.

Each device hosts one anchor 1.5 m in front of its camera a second after it is first placed; every device shows
every anchor it receives. Overlap comes from the renderer's record of the surfaces each frame sees (two devices
overlap from the first frame pair sharing 20 % of them); a scene without it is scored from its first frame. With
``--rejoin-seconds``, the stack is then stopped and started again on the same data, and each device joins the
saved space anew (another device id): the time to relocalise, and the anchors it receives, are scored as well.
Scores: ``arcoord.evaluation.coordination``. JSON, and a PNG of every device's global trajectory over its truth.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from arcoord.cli import reporting
from arcoord.cli.live import SELECTOR_MODEL_HELP, cpu_s
from arcoord.common.errors import ArcoordError

log = logging.getLogger(__name__)

SPACE = "coord"
T_CAM_ANCHOR = np.array([[1.0, 0, 0, 0.0], [0, 1.0, 0, 0.0], [0, 0, 1.0, 1.5], [0, 0, 0, 1.0]])  # 1.5 m ahead
HOST_AFTER_S = 1.0
# The bus a run's stack uses: plain TCP on loopback; mutual TLS on every link; and a router per device and per
# space, each ruled for its tenant only (``LocalStack``'s ``bus_tls`` and ``bus_tenant_routers``)
BUS_MODES = {"plain": {}, "tls": {"bus_tls": True}, "tenants": {"bus_tls": True, "bus_tenant_routers": True}}
BUS_HELP = "the stack's bus: plain TCP, mutual TLS on every link, or TLS with a router ruled per device and space"


def add_parser(sub) -> None:
    p = sub.add_parser("coordination", help="devices of one scene through the stack at once: alignment, anchors")
    p.add_argument("--scene", type=Path, required=True, help="a folder of EuRoC folders in one world frame")
    p.add_argument("--mode", nargs="+", choices=["lockstep", "realtime"], default=["lockstep"])
    p.add_argument("--engines", default="vio", help="engines of every device: a preset or a,b")
    p.add_argument("--seconds", type=float, default=0.0, help="stream at most this much of each device (0: all)")
    p.add_argument("--rejoin-seconds", type=float, default=10.0,
                   help="then join the saved space again with every device for this long (0: not)")  # fmt: skip
    p.add_argument("--frame-timeout", type=float, default=3.0, help="lockstep: seconds to wait for each frame")
    p.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    p.add_argument("--selector-model", default="shipped", help=SELECTOR_MODEL_HELP)
    p.add_argument("--bus", choices=sorted(BUS_MODES), default="plain", help=BUS_HELP)
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None, help="PNG (default: beside the JSON)")
    p.add_argument("--rescore", action="store_true",
                   help="run nothing: score the runs recorded beside --json again with this version's scoring")
    p.add_argument("--record", type=Path, default=None,
                   help="write the space's keyframes and engine poses of the first run to this file (for "
                        "`arcoord bench globalmap`)")  # fmt: skip
    p.set_defaults(func=run_coordination)


@dataclass
class SceneDevice:
    name: str
    folder: Path
    sequence: object
    start_s: float  # on the scene clock
    first_overlap_s: float | None = None


def read_scene(scene: Path, seconds: float = 0.0) -> list[SceneDevice]:
    """The scene's devices (folders holding ``mav0``), their start on the scene clock and first overlaps."""
    from arcoord.common.datasets.euroc import read_euroc

    folders = sorted(p for p in Path(scene).iterdir() if (p / "mav0").is_dir())
    if not folders:
        raise ArcoordError(f"{scene} holds no EuRoC folders (device/mav0): not a scene")
    sequences = {f.name: read_euroc(f) for f in folders}
    t0 = min(int(s.frame_stamps_ns[0]) for s in sequences.values())
    devices = [SceneDevice(f.name, f, sequences[f.name], (int(sequences[f.name].frame_stamps_ns[0]) - t0) * 1e-9)
               for f in folders]  # fmt: skip
    overlaps = first_overlaps(scene, [d.name for d in devices], t0, seconds)
    for d in devices:
        d.first_overlap_s = overlaps.get(d.name)
    return devices


def first_overlaps(scene: Path, names: list[str], t0_ns: int, seconds: float) -> dict[str, float | None]:
    """Each device's first overlap with any other (scene clock), from the surfaces record; {} without one."""
    try:
        from arcoord.device.synth.visibility import ensure_surfaces, first_overlap, read_surfaces

        ensure_surfaces(scene)
        records = {n: read_surfaces(Path(scene) / n) for n in names}
    except Exception as exc:  # not a rendered scene: scored from each device's first frame
        log.warning("%s: no surfaces record (%s): overlap counted from each device's first frame", scene, exc)
        return {}
    out: dict[str, float | None] = {n: None for n in names}
    for a in names:
        for b in names:
            if a >= b:
                continue
            o = first_overlap(records[a], records[b])
            if o is None:
                continue
            t = (o.stamp_ns - t0_ns) * 1e-9
            if seconds and t > seconds:
                continue
            for n in (a, b):
                out[n] = t if out[n] is None else min(out[n], t)
    return out


@dataclass
class MapRecorder:
    """The space's alignments and each map's keyframe poses, heard on the bus (the benchmark's own listener); with
    ``record``, every keyframe and engine pose also goes to that file (``recording``)."""

    session: object
    record: Path | None = None
    space: str = SPACE
    keyframes: dict = field(default_factory=dict)  # (device, engine, epoch) -> {keyframe_id: (frame_seq, T)}
    alignments: list = field(default_factory=list)  # (device, engine, epoch, keyframe_id, T_global_local, valid)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self):
        from arcoord.common import keys

        self._writer = None
        if self.record is not None:
            from arcoord.cli.recording import RecordingWriter

            self._writer = RecordingWriter(self.record)
        self._subscribers = [
            self.session.declare_subscriber(keys.keyframes_of_space(self.space), self._on_keyframe),
            self.session.declare_subscriber(keys.alignments_of_space(self.space), self._on_alignment),
        ]
        if self._writer is not None:
            poses = keys.engine_poses_of_space(self.space)
            self._subscribers.append(self.session.declare_subscriber(poses, self._on_pose))

    def _on_pose(self, sample) -> None:
        self._writer.write(str(sample.key_expr), sample.payload.to_bytes())

    def _on_keyframe(self, sample) -> None:
        from arcoord.common.pb import bus_pb2
        from arcoord.common.poses import pose_matrix

        payload = sample.payload.to_bytes()
        if self._writer is not None:
            self._writer.write(str(sample.key_expr), payload)
        kf = bus_pb2.Keyframe.FromString(payload)
        with self.lock:
            self.keyframes.setdefault((kf.header.device, kf.engine, kf.map_epoch), {})[kf.keyframe_id] = (
                int(kf.header.frame_seq), pose_matrix(kf.T_local_cam))

    def _on_alignment(self, sample) -> None:
        from arcoord.common.pb import bus_pb2
        from arcoord.common.poses import pose_matrix

        a = bus_pb2.Alignment.FromString(sample.payload.to_bytes())
        with self.lock:
            self.alignments.append((a.device, a.engine, a.map_epoch, int(a.keyframe_id), pose_matrix(a.T_global_local),
                                    a.valid, a.via))  # fmt: skip

    def of_device(self, device: str) -> list[tuple]:
        """(T_global_local, T_local_cam of its keyframe, frame index) of the device's valid alignments."""
        out = []
        with self.lock:
            for d, e, ep, kf_id, T, valid, _ in self.alignments:
                kf = self.keyframes.get((d, e, ep), {}).get(kf_id)
                if d == device and valid and kf is not None:
                    out.append((T, kf[1], kf[0]))
        return out

    def close(self) -> None:
        for s in self._subscribers:
            s.undeclare()
        if self._writer is not None:
            self._writer.close()


def host_due(streamer) -> int | None:
    """The frame a device hosts its anchor at: its newest globally valid one, once it has been placed for
    ``HOST_AFTER_S`` (None before)."""
    with streamer.lock:
        valid = [(k, r.sequence_stamp_ns) for k, r in sorted(streamer.records.items())
                 if r.pose is not None and r.pose.global_valid]  # fmt: skip
    if not valid or (valid[-1][1] - valid[0][1]) * 1e-9 < HOST_AFTER_S:
        return None
    return valid[-1][0]


def host_anchor(streamer, frame: int, anchor_id: str) -> bool:
    """Host the device's anchor ``T_CAM_ANCHOR`` ahead of its camera at ``frame``, through its session."""
    try:
        streamer.client.host_anchor_at(frame, T_CAM_ANCHOR, payload=b"{}", ttl_s=3600.0, anchor_id=anchor_id)
        return True
    except ArcoordError as exc:
        log.warning("%s: hosting its anchor failed: %s", anchor_id, exc)
        return False


def _realtime_device(conn, reply: dict, folder: str, frames: int, offset_ns: int, drift_ppm: float,
                     anchor_id: str) -> None:  # fmt: skip
    """One device of a real-time run in a process of its own (a phone has a CPU of its own; as threads beside the
    router, the phones' Python work would wait on each other): connect, stream at the camera rate from the start
    the parent sends, host its anchor, and hand back what it got."""
    from arcoord.cli.live import DEVICE_NICE
    from arcoord.device.sdk.client import DeviceClock
    from arcoord.device.simulator.streamer import DeviceStreamer

    try:
        try:
            os.nice(DEVICE_NICE)
        except OSError:  # not permitted: it shares the CPU as it is
            pass
        events: list = []  # (frame index, anchor id, T_global_anchor)
        hosted: list = []

        def on_anchor(anchor) -> None:
            events.append((len(streamer.records), anchor.anchor_id, np.asarray(anchor.T_global_anchor, float)))

        def host(frame: int) -> None:
            if not host_anchor(streamer, frame, anchor_id):
                hosted[:] = [(anchor_id, None)]

        streamer = DeviceStreamer(reply, folder, DeviceClock(offset_ns, drift_ppm), on_anchor=on_anchor)
        with streamer:
            conn.send("ready")
            streamer.start_ns = streamer.clock.from_monotonic(conn.recv())
            cpu_start_s = sum(os.times()[:2])
            hosting = None
            for i in range(frames):
                streamer.send(i, pace=True)
                if anchor_id and not hosted and (frame := host_due(streamer)) is not None:
                    hosted.append((anchor_id, frame))
                    hosting = threading.Thread(target=host, args=(frame,), daemon=True)
                    hosting.start()
            time.sleep(1.5)  # the last poses in flight
            if hosting is not None:
                hosting.join(10.0)
            with streamer.lock:
                records = dict(streamer.records)
            result = streamer.result()
            cpu_s = sum(os.times()[:2]) - cpu_start_s
        conn.send(("ok", records, result, hosted[0] if hosted else None, list(events), cpu_s))
    except BaseException as exc:  # the parent reports it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))


class StreamedDevice:
    """What a device process streamed, read as a live streamer's (``records``, ``lock``, ``result()``)."""

    def __init__(self, records: dict, result):
        self.records, self.lock, self._result = records, threading.Lock(), result

    def result(self):
        return self._result

    def __exit__(self, *exc) -> None:
        pass


class Driver:
    """The scene's devices on one stack: streamers, their poses and anchors, lockstep or real time.

    ``remote`` (real time): each device streams from a process of its own, started by ``realtime``; otherwise
    every device's streamer lives here, connected at once."""

    def __init__(self, stack, bus, devices: list[SceneDevice], engines: str, suffix: str = "", seconds: float = 0.0,
                 starts: bool = True, host_anchors: bool = True, clocks: dict | None = None,
                 remote: bool = False):  # fmt: skip
        from arcoord.cli.accuracy import PoseCollector
        from arcoord.common.calibration import DeviceCalibration
        from arcoord.device.sdk.client import DeviceClock
        from arcoord.device.simulator.streamer import DeviceStreamer

        self.devices = devices
        self.names = {d.name: d.name + suffix for d in devices}
        self.frames = {}
        self.start_s = {d.name: d.start_s if starts else 0.0 for d in devices}
        self.anchor_events: list = []  # (device, frame index, anchor)
        self.hosted: dict = {}  # device -> (anchor id, frame index)
        self.host_anchors = host_anchors
        self.collectors, self.streamers, self.replies = {}, {}, {}
        self.clocks = clocks or {}
        self.stream_s = 0.0  # how long the devices streamed
        self.phone_cpu_s: dict[str, float] = {}  # remote: each simulated phone's own CPU time while it streamed
        for d in devices:
            name = self.names[d.name]
            n = len(d.sequence)
            if seconds:
                n = min(n, int(seconds * d.sequence.camera.rate_hz))
            self.frames[d.name] = n
            reply = stack.register(SPACE, name, DeviceCalibration.of_sequence(d.sequence), engines=engines)
            engine_names = [s["name"].removeprefix("engine:") for s in reply["services"]
                            if s["name"].startswith("engine:")]  # fmt: skip
            self.collectors[d.name] = PoseCollector(bus, SPACE, name, engine_names)
            self.replies[d.name] = reply
            if remote:
                continue
            offset_ms, drift_ppm = self.clocks.get(d.name, (0.0, 0.0))
            self.streamers[d.name] = DeviceStreamer(reply, d.sequence, DeviceClock(round(offset_ms * 1e6), drift_ppm),
                                                    on_anchor=self._anchor_handler(d.name))  # fmt: skip
        for s in self.streamers.values():
            s.__enter__()

    def _anchor_handler(self, name: str):
        def on_anchor(anchor) -> None:
            streamer = self.streamers.get(name)
            index = len(streamer.records) if streamer is not None else 0
            self.anchor_events.append((name, index, anchor))

        return on_anchor

    def lockstep(self, frame_timeout_s: float, progress=None) -> None:
        def scene_s(d, i: int) -> float:
            stamps_ns = d.sequence.frame_stamps_ns
            return self.start_s[d.name] + (int(stamps_ns[i]) - int(stamps_ns[0])) * 1e-9

        events = sorted((scene_s(d, i), d.name, i) for d in self.devices for i in range(self.frames[d.name]))
        started = time.monotonic()
        for k, (_, name, i) in enumerate(events):
            frame_seq = self.streamers[name].send(i, pace=False)
            self.collectors[name].wait_frame(frame_seq, frame_timeout_s)
            self.streamers[name].wait_pose(frame_seq, frame_timeout_s)
            self._maybe_host(name)
            if progress is not None:
                progress(k + 1, len(events))
        self.stream_s = time.monotonic() - started

    def realtime(self, progress=None) -> None:
        """Every device at its camera rate, each from a process of its own, on the scene's shared clock."""
        import multiprocessing

        context = multiprocessing.get_context("spawn")
        pipes, processes = {}, {}
        for d in self.devices:
            ours, theirs = context.Pipe()
            offset_ms, drift_ppm = self.clocks.get(d.name, (0.0, 0.0))
            anchor_id = f"{self.names[d.name]}-anchor" if self.host_anchors else ""
            processes[d.name] = context.Process(
                target=_realtime_device, name=f"device-{d.name}", daemon=True,
                args=(theirs, self.replies[d.name], str(d.folder), self.frames[d.name], round(offset_ms * 1e6),
                      drift_ppm, anchor_id),
            )  # fmt: skip
            processes[d.name].start()
            pipes[d.name] = ours
        try:
            for name, conn in pipes.items():
                ready = conn.recv() if conn.poll(120.0) else ("error", "not connected within 120 s")
                if ready != "ready":
                    raise ArcoordError(f"device {name}: its process failed: {ready[1]}")
            t0 = time.monotonic_ns() + 300_000_000
            for d in self.devices:
                pipes[d.name].send(t0 + int(self.start_s[d.name] * 1e9))
            total = max(self.start_s[d.name] + self.frames[d.name] / d.sequence.camera.rate_hz for d in self.devices)
            done: dict = {}
            while len(done) < len(pipes):
                for name, conn in pipes.items():
                    if name not in done and conn.poll(0.1):
                        done[name] = conn.recv()
                    elif name not in done and not processes[name].is_alive() and not conn.poll():
                        done[name] = ("error", f"exited with code {processes[name].exitcode}")
                if progress is not None:
                    progress(min(total, (time.monotonic_ns() - t0) * 1e-9), total)
            self.stream_s = (time.monotonic_ns() - t0) * 1e-9
        finally:
            for p in processes.values():
                p.join(10.0)
                if p.is_alive():
                    p.kill()
        for name, message in done.items():
            if message[0] != "ok":
                raise ArcoordError(f"device {name}: its process failed: {message[1]}")
            _, records, result, hosted, events, self.phone_cpu_s[name] = message
            self.streamers[name] = StreamedDevice(records, result)
            if hosted is not None:
                self.hosted[name] = hosted
            self.anchor_events += [(name, index, SimpleNamespace(anchor_id=a, T_global_anchor=T))
                                   for index, a, T in events]  # fmt: skip

    def _maybe_host(self, name: str) -> None:
        """Host this device's anchor a second after its first global pose, at its newest globally valid frame."""
        if name in self.hosted or not self.host_anchors:
            return
        streamer = self.streamers[name]
        frame = host_due(streamer)
        if frame is None:
            return
        anchor_id = f"{self.names[name]}-anchor"
        self.hosted[name] = (anchor_id, frame)
        if not host_anchor(streamer, frame, anchor_id):
            self.hosted[name] = (anchor_id, None)

    def close(self) -> None:
        for s in self.streamers.values():
            s.__exit__(None, None, None)
        for c in self.collectors.values():
            c.close()


def device_records(driver: Driver, recorder: MapRecorder, scene_devices: list[SceneDevice]):
    """``DeviceRecord``s of what the driver's devices got back (keyed by their scene names)."""
    from arcoord.common.poses import pose_matrix
    from arcoord.evaluation.coordination import DeviceRecord

    out = {}
    for d in scene_devices:
        streamer = driver.streamers[d.name]
        n = driver.frames[d.name]
        T_world_cam = d.sequence.camera_trajectory().poses()[:n]
        t0 = int(d.sequence.frame_stamps_ns[0])
        times = driver.start_s[d.name] + (d.sequence.frame_stamps_ns[:n].astype(np.int64) - t0) * 1e-9
        local, glob = [None] * n, [None] * n
        with streamer.lock:
            for k, r in streamer.records.items():
                if k < n and r.pose is not None and r.pose.pose_valid:
                    local[k] = pose_matrix(r.pose.T_local_cam)
                    if r.pose.global_valid:
                        glob[k] = pose_matrix(r.pose.T_global_cam)
        collector = driver.collectors[d.name]
        epochs = {(e, p.map_epoch) for e, poses in collector.poses.items() for p in poses.values()}
        alignments = [(T, Tk, i) for T, Tk, i in recorder.of_device(driver.names[d.name]) if i < n]
        out[d.name] = DeviceRecord(d.name, times, T_world_cam, local, glob, d.first_overlap_s, alignments, len(epochs))
    return out


def anchor_records(drivers: list[Driver], records: dict[str, dict]):
    """``AnchorRecord``s of every hosted anchor, with what each device of each driver held of it."""
    from arcoord.evaluation.coordination import AnchorRecord

    out = {}
    for driver in drivers:
        for name, (anchor_id, frame) in driver.hosted.items():
            if frame is None:
                continue
            T_world = records[id(driver)][name].T_world_cam[frame] @ T_CAM_ANCHOR
            out[anchor_id] = AnchorRecord(anchor_id, name if driver is drivers[0] else f"{name}*", T_world)
    for driver in drivers:
        for name, index, anchor in list(driver.anchor_events):
            a = out.get(anchor.anchor_id)
            if a is not None:
                key = name if driver is drivers[0] else f"{name}{' (rejoined)'}"
                a.seen.setdefault(key, []).append((index, np.asarray(anchor.T_global_anchor, float)))
    return out


def constraints_of(stack) -> list[dict]:
    """Every constraint the space's global map accepted (over gRPC, as the admin API reaches it)."""
    from arcoord.common import control
    from arcoord.common.pb import control_pb2, control_pb2_grpc
    from arcoord.common.poses import pose_matrix

    with stack.client() as client:
        space = client.get(f"/v1/spaces/{SPACE}").json()
    address = (space.get("globalmap") or {}).get("grpc")
    if not address:
        return []
    with control.channel(address, stack.control_tls) as channel:
        reply = control_pb2_grpc.GlobalMapStub(channel).Constraints(control_pb2.ConstraintsRequest(), timeout=30)
    return [{"kind": c.kind, "device_a": c.device_a, "frame_seq_a": c.frame_seq_a, "device_b": c.device_b,
             "frame_seq_b": c.frame_seq_b, "T_a_b": pose_matrix(c.T_a_b), "inliers": c.inliers}
            for c in reply.constraints if c.kind == "match"]  # fmt: skip


def run_mode(mode: str, devices: list[SceneDevice], args, console, model: str, run_dir: Path) -> dict:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from arcoord.cli.live import engine_reports
    from arcoord.common.bus import open_session
    from arcoord.orchestrator.stack import LocalStack

    data_dir = run_dir / "data"
    started = time.monotonic()
    drivers, records, constraints = [], {}, []
    columns = (TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn())
    runs = [("", 0.0, True)] + ([("-again", args.rejoin_seconds, False)] if args.rejoin_seconds > 0 else [])
    for suffix, seconds, starts in runs:
        with (
            LocalStack(vocabulary=args.vocabulary, run_dir=run_dir / f"stack{suffix}", log_level="WARNING",
                       selector_model=model, data_dir=data_dir,
                       **BUS_MODES[getattr(args, "bus", "plain")]) as stack,
            open_session(stack.observer_bus()) as bus,
        ):  # fmt: skip
            recorder = MapRecorder(bus, None if suffix else getattr(args, "record", None))
            driver = Driver(stack, bus, devices, args.engines, suffix, seconds or args.seconds, starts,
                            host_anchors=not suffix, clocks=getattr(args, "clocks", None),
                            remote=mode == "realtime")  # rejoining: shows only
            pids = service_pids(stack, driver)
            cpu_before = {name: cpu_s(pid) for name, pid in pids.items()}
            what = "rejoining the saved space" if suffix else f"{len(devices)} devices"
            with Progress(*columns, console=console, transient=True) as progress:
                task = progress.add_task(f"{mode}: {what}", total=None)

                def tick(done, total):
                    progress.update(task, completed=done, total=total)

                if mode == "lockstep":
                    driver.lockstep(args.frame_timeout, tick)
                else:
                    driver.realtime(tick)
            time.sleep(1.0)
            if not suffix:
                frames = sum(len(s.records) for s in driver.streamers.values())
                cpu = {name: cpu_s(pid) for name, pid in pids.items()}
                cpu_ms_per_frame = {name: 1e3 * (cpu[name] - cpu_before[name]) / max(frames, 1)
                                    for name in pids if cpu[name] is not None and cpu_before[name] is not None}
                cpu_ms_per_frame.update({f"{driver.names[n]}/phone": 1e3 * c / max(frames, 1)
                                         for n, c in driver.phone_cpu_s.items()})  # fmt: skip
                streams = {d.name: driver.streamers[d.name].result() for d in devices}
                driver_s = driver.stream_s
                engines = {d.name: engine_reports(d.sequence, streams[d.name], driver.collectors[d.name])
                           for d in devices}  # fmt: skip
            constraints += constraints_of(stack)
            records[id(driver)] = device_records(driver, recorder, devices)
            driver.close()
            recorder.close()
            drivers.append(driver)
            # the devices are not unregistered: that would forget their maps, which the rejoin relies on
    first = records[id(drivers[0])]
    rejoined = {drivers[1].names[n]: r for n, r in records[id(drivers[1])].items()} if len(drivers) > 1 else {}
    for r in rejoined.values():
        r.first_overlap_s = 0.0  # the saved space holds what it sees from its first frame
    raw = {"first": first, "rejoined": rejoined, "anchors": anchor_records(drivers, records),
           "constraints": constraints, "overlapping": any(d.first_overlap_s is not None for d in devices)}
    report = {"wall_s": round(time.monotonic() - started, 1), "cpu_ms_per_frame": cpu_ms_per_frame,
              **score_run(**raw), "engines": engines,
              "cores_used": load_cores(cpu_ms_per_frame, frames, driver_s)}  # fmt: skip
    T_world_global = np.array(report["T_world_global"])
    anchors = raw["anchors"]
    report["_raw"] = raw
    report["_records"] = (first, anchors, T_world_global)
    report["_streams"] = streams
    return report


def load_cores(cpu_ms_per_frame: dict[str, float], frames: int, stream_s: float) -> dict:
    """Cores the services and the simulated phones kept busy while the devices streamed (``stream_s``), beside
    the machine's."""
    if stream_s <= 0:
        return {}
    phones = sum(v for k, v in cpu_ms_per_frame.items() if k.endswith("/phone"))
    services = sum(cpu_ms_per_frame.values()) - phones
    return {"services": services * frames / stream_s / 1e3, "phones": phones * frames / stream_s / 1e3,
            "machine": os.cpu_count()}  # fmt: skip


def score_run(first: dict, rejoined: dict, anchors: dict, constraints: list, overlapping: bool) -> dict:
    """The report of one mode's run from what it recorded (also what ``--rescore`` runs again)."""
    from arcoord.evaluation import coordination as score

    report: dict = {"devices": {}, "rejoined": {}}
    T_world_global = score.fit_world_global(list(first.values()))
    if T_world_global is None:
        T_world_global = np.eye(4)
        report["note"] = "fewer than three global poses: no world alignment of the space"
    report["T_world_global"] = T_world_global.tolist()
    for name, r in first.items():
        report["devices"][name] = score.score_device(r, T_world_global)
        report["devices"][name]["shared_view_share"] = score.shared_view_share(
            r, [o for n, o in first.items() if n != name])
    for name, r in rejoined.items():
        report["rejoined"][name] = score.score_device(r, T_world_global)
        # the saved space holds what every device saw before, its own first run too
        report["rejoined"][name]["shared_view_share"] = score.shared_view_share(
            r, list(first.values()) + [o for n, o in rejoined.items() if n != name])
    by_key = dict(first)
    by_key.update({f"{n.removesuffix('-again')} (rejoined)": r for n, r in rejoined.items()})
    report["anchors"] = {a: score.score_anchor(rec, by_key) for a, rec in anchors.items()}
    by_device = {**first, **rejoined}

    def frame_index(device: str, frame_seq: int):
        r = by_device.get(device)
        return frame_seq if r is not None and 0 <= frame_seq < len(r.frame_times_s) else None

    report["constraints"] = score.false_merges(constraints, by_device, frame_index)
    report["overlapping"] = overlapping
    report["targets"] = score.targets(report, overlapping)
    return report


def service_pids(stack, driver: Driver) -> dict[str, int]:
    """The pids of this process, the gateway, the space's global map and every device service (their CPU time)."""
    # this process: the Zenoh router, the orchestrator, the benchmark's listeners (and the phones in lockstep)
    pids = {"gateway": stack.gateway.pid, "router+orchestrator": os.getpid()}
    with stack.client() as client:
        for name in driver.names.values():
            for service in client.get(f"/v1/devices/{SPACE}/{name}").json().get("services", []):
                if service.get("pid"):
                    pids[f"{name}/{service['name']}"] = service["pid"]
        globalmap = client.get(f"/v1/spaces/{SPACE}").json().get("globalmap") or {}
    if globalmap.get("pid"):
        pids["globalmap"] = globalmap["pid"]
    return pids



def run_coordination(args: argparse.Namespace) -> int:
    from arcoord.cli.live import selector_model_option
    from arcoord.cli.output import make_console
    from arcoord.cli.vocab import ensure_vocabulary
    from arcoord.orchestrator.backends.base import engines_of

    console = make_console()
    if args.rescore:
        return rescore(args, console)
    model, selector = selector_model_option(args.selector_model, engines_of(args.engines))
    ensure_vocabulary(args.vocabulary, console)
    devices = read_scene(args.scene, args.seconds)
    for noisy in ("arcoord", "httpx", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    def overlap(d: SceneDevice) -> str:
        return "none" if d.first_overlap_s is None else f"{d.first_overlap_s:.2f} s"

    console.print(f"scene {args.scene}: " + ", ".join(
        f"{d.name} (from {d.start_s:.1f} s, first overlap {overlap(d)})" for d in devices))
    report: dict = {
        "benchmark": "coordination", "scene": str(args.scene), "engines": args.engines, "selector": selector,
        "command": reporting.command_line("coordination", args),
        "machine": reporting.machine(),
        "modes": {},
    }  # fmt: skip
    plot_path = args.plot or args.json.with_suffix(".png")
    figures, raws = {}, {}
    for mode in args.mode:
        run_dir = Path(tempfile.mkdtemp(prefix=f"arcoord-bench-coordination-{mode}-"))
        result = run_mode(mode, devices, args, console, model, run_dir)
        figures[mode] = result.pop("_records")
        result.pop("_streams")
        raws[mode] = result.pop("_raw")
        report["modes"][mode] = result
        save_raw(raws, args.json)
        print_mode(mode, result, console)
        write(report, args.json)
    plot(figures, plot_path, args.scene.name)
    console.print(f"wrote {args.json} and {plot_path}")
    return 0


def _raw_path(json_path: Path) -> Path:
    return json_path.with_suffix(".runs.pkl")


def save_raw(raws: dict, json_path: Path) -> None:
    """What each mode recorded (poses, alignments, anchors, constraints), beside the report, for ``--rescore``."""
    import pickle

    with _raw_path(json_path).open("wb") as f:
        pickle.dump(raws, f)


def rescore(args: argparse.Namespace, console) -> int:
    """Score the runs saved beside ``--json`` again (a report this project wrote: pickle is trusted here)."""
    import pickle

    path = _raw_path(args.json)
    if not path.is_file() or not args.json.is_file():
        raise ArcoordError(f"no saved runs beside {args.json} ({path}): run the benchmark first")
    report = json.loads(args.json.read_text())
    with path.open("rb") as f:
        raws = pickle.load(f)
    figures = {}
    for mode, raw in raws.items():
        kept = {k: report["modes"][mode][k] for k in ("wall_s", "cpu_ms_per_frame")}
        report["modes"][mode] = {**kept, **score_run(**raw)}
        figures[mode] = (raw["first"], raw["anchors"], np.array(report["modes"][mode]["T_world_global"]))
        print_mode(mode, report["modes"][mode], console)
    report["rescored"] = True
    write(report, args.json)
    plot(figures, args.plot or args.json.with_suffix(".png"), args.scene.name)
    console.print(f"rescored {args.json}")
    return 0


def write(report: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, default=float) + "\n")


def _cm(summary: dict, key: str = "p90") -> str:
    return "-" if not summary.get("n") else f"{100 * summary[key]:.1f}"


def print_mode(mode: str, r: dict, console) -> None:
    from rich.table import Table

    table = Table(title=f"coordination, {mode}")
    for c in ("device", "overlap (s)", "aligned (s)", "to align (s)", "align err p90 (cm/deg)", "ATE (cm)",
              "valid after +2 s", "of posed", "jump max (cm)", "epochs"):  # fmt: skip
        table.add_column(c, justify="left" if c == "device" else "right")
    for group in ("devices", "rejoined"):
        for name, d in r[group].items():
            def f(v, fmt="{:.2f}"):
                return "-" if v is None else fmt.format(v)

            err = "-" if not d["alignment_error_m"].get("n") else (
                f"{100 * d['alignment_error_m']['p90']:.1f} / {d['alignment_error_deg']['p90']:.2f}")  # fmt: skip
            table.add_row(name, f(d["first_overlap_s"]), f(d["first_aligned_s"]), f(d["time_to_alignment_s"]), err,
                          f(d["ate_m"] and 100 * d["ate_m"], "{:.1f}"), f(d["valid_share_from_overlap_2s"]),
                          f(d.get("valid_share_of_posed_from_overlap_2s")), _cm(d["jump_m"], "max"),
                          str(d["epochs"]))  # fmt: skip
    console.print(table)
    load = r.get("cores_used") or {}
    if load:
        busy = load["services"] + load["phones"]
        console.print(f"while streaming, the services kept {load['services']:.2f} cores busy and the simulated phones "
                      f"{load['phones']:.2f}, on a {load['machine']}-core machine"
                      + (": over its capacity, so frames wait and engines skip them (no pose)"
                         if busy > 0.9 * load["machine"] else ""))  # fmt: skip
    shared = [f"{name} {100 * d['shared_view_share']:.0f} %" for group in ("devices", "rejoined")
              for name, d in r[group].items() if d.get("shared_view_share") is not None]  # fmt: skip
    if shared:
        console.print("frames from overlap with another device's camera within 1 m and 30 deg (truth): "
                      + ", ".join(shared))  # fmt: skip
    for anchor_id, seen in r["anchors"].items():
        parts = ", ".join(f"{dev} {_cm(v['error_m'])} cm" for dev, v in seen.items())
        console.print(f"anchor {anchor_id}: world error p90 by device: {parts}")
    c = r["constraints"]
    console.print(f"cross-device constraints: {c['checked']} accepted, {c['false']} false (> 10 cm or 5 deg); "
                  f"targets: {', '.join(k for k, v in r['targets'].items() if v) or 'none'} met; "
                  f"missed: {', '.join(k for k, v in r['targets'].items() if not v) or 'none'}")  # fmt: skip


def plot(figures: dict, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(figures), figsize=(7 * len(figures), 6.5), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (mode, (records, anchors, T_world_global)) in zip(axes[0], figures.items()):
        for k, (name, r) in enumerate(records.items()):
            colour = colours[k % len(colours)]
            ax.plot(r.T_world_cam[:, 0, 3], r.T_world_cam[:, 1, 3], color="0.75", linewidth=1)
            g = np.array([(T_world_global @ T)[:3, 3] for T in r.T_global_cam if T is not None]).reshape(-1, 3)
            ax.plot(g[:, 0], g[:, 1], color=colour, linewidth=1.2, label=f"{name} (global)")
        for a in anchors.values():
            ax.plot(*a.T_world_anchor[:2, 3], "kx", markersize=9)
            ax.annotate(a.anchor_id, a.T_world_anchor[:2, 3], fontsize=7)
        ax.set_title(f"{title}: {mode} (grey: truth; x: anchors where hosted)")
        ax.set_xlabel("world x (m)")
        ax.set_ylabel("world y (m)")
        ax.axis("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
