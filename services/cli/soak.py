"""``arcoord bench soak``: honest devices stream for minutes through the local stack while hostile traffic hits
every door an outsider reaches; memory of every service, queues, rejections and the honest devices' service are
followed over time.

The stack is the one ``bench latency`` runs (in-process router and orchestrator, the gateway and every device's
services as processes of their own). ``--devices`` simulated phones (each its own process) walk a rendered
sequence again and again at ``--fps`` (every n-th frame, with all the IMU between) for ``--minutes``. Beside them,
from this process: UDP garbage and forged datagrams claiming the honest sessions (each from one of many source
addresses on the loopback net: 127.0.0.2 up), WebSocket hellos with forged tokens or hostile JSON, and anonymous
REST requests with large bodies (``--hostile-per-s`` of each kind together); an attacker would spend its own
machine's CPU, this one shares the platform's cores, so the rate it reached and the CPU it took are reported.
Every 10 s: the resident memory of every service, the decoders' queue depth, the gateway's rejection counters.
Reported: each service's memory after the first minute and at the end (growth share), the queues' maximum, every
hostile message sent against what the gateway and the API counted, and each honest device's share of frames
answered per minute. JSON, and a PNG of memory over time.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import queue as queue_module
import socket
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from arcoord.cli import reporting
from arcoord.common.errors import ArcoordError

log = logging.getLogger(__name__)

SPACE = "soak"
SAMPLE_INTERVAL_S = 10.0
GLOBALMAP_COUNTS = ("keyframes", "landmarks", "constraints", "anchors", "keyframes_culled")
WARMUP_S = 60.0  # memory is compared from here on (caches, models, the bus's buffers settle before)
TARGETS = {"rss_growth_share": 0.10}
SOURCE_HOSTS = 200  # hostile datagrams come from 127.0.0.2 ... 127.0.0.(1 + this)


def add_parser(sub) -> None:
    p = sub.add_parser("soak", help="honest devices for minutes beside hostile traffic: memory, queues, rejections")
    p.add_argument("--devices", type=int, default=3)
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--fps", type=float, default=10.0, help="frames a second each device sends")
    p.add_argument("--engines", default="vio")
    p.add_argument("--hostile-per-s", type=float, default=200.0, help="hostile messages a second, all kinds")
    p.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    p.add_argument("--cache", type=Path, default=Path("data/sequences"), help="where the walk is rendered once")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None, help="PNG (default: beside the JSON)")
    p.add_argument("--record", type=Path, default=None,
                   help="also write every keyframe and engine pose heard on the bus to this file (a recording)")
    p.set_defaults(func=run_soak)


# -- pure parts -------------------------------------------------------------------------------------------------


def memory_trend(samples: dict[str, list[tuple[float, int]]], warmup_s: float = WARMUP_S) -> dict[str, dict]:
    """Per service, from (seconds since start, RSS bytes) samples: MB at the first sample after ``warmup_s``, at
    the end and at most, and the growth from the first to the end as a share of the first."""
    out = {}
    for name, series in samples.items():
        after = [(t, rss) for t, rss in series if t >= warmup_s]
        if len(after) < 2:
            continue
        first, last = after[0][1], after[-1][1]
        peak = max(r for _, r in after)
        out[name] = {"after_warmup_mb": first / 2**20, "end_mb": last / 2**20, "max_mb": peak / 2**20,
                     "growth_share": (last - first) / max(first, 1)}  # fmt: skip
    return out


def per_minute_completion(sent_s: np.ndarray, answered: np.ndarray, minutes: float) -> list[float]:
    """The share of frames answered with a pose, per minute of sending (``sent_s``: seconds since the start)."""
    out = []
    for m in range(int(np.ceil(minutes))):
        in_minute = (sent_s >= 60.0 * m) & (sent_s < 60.0 * (m + 1))
        if in_minute.any():
            out.append(float(answered[in_minute].mean()))
    return out


def garbage_datagram(rng: np.random.Generator) -> bytes:
    return rng.integers(0, 256, int(rng.integers(1, 1400)), dtype=np.uint8).tobytes()


def forged_datagram(rng: np.random.Generator, session_id: int) -> bytes:
    """A well-formed sealed VIDEO or HELLO datagram of a real session, with a tag nobody could make (a forger's)."""
    from arcoord.common import wire

    type_ = wire.VIDEO if rng.random() < 0.7 else wire.HELLO
    body = rng.integers(0, 256, int(rng.integers(0, 900)) if type_ == wire.VIDEO else 0, dtype=np.uint8).tobytes()
    seq = int(rng.integers(1, 1 << 62))
    head = wire.HEADER.pack(wire.MAGIC, wire.SEALED_VERSION, type_, session_id, seq) + body
    return head + rng.integers(0, 256, wire.MAC_BYTES, dtype=np.uint8).tobytes()


def hostile_hello(rng: np.random.Generator) -> str:
    """A first WebSocket message no gateway may admit: a forged token, no token, or JSON nested past the limit."""
    kind = int(rng.integers(0, 3))
    if kind == 0:
        return json.dumps({"type": "hello", "token": "eyJhbGciOiJIUzI1NiJ9." + "x" * 40 + ".sig", "protocols": [3]})
    if kind == 1:
        return json.dumps({"type": "hello", "protocols": [3, 2, 1]})
    return "[" * 5000 + "]" * 5000


# -- hostile traffic ------------------------------------------------------------------------------------------


class HostileTraffic:
    """Threads sending, at ``per_s`` in all, datagrams to ``udp`` (garbage, and forgeries of ``session_ids``)
    from many loopback source addresses, hostile WebSocket hellos to ``ws_url`` and anonymous large REST bodies
    to ``api_url``, each kind from a thread of its own. ``sent`` counts what went, by kind; ``cpu_s`` holds each
    sender's CPU time once it ended."""

    def __init__(self, udp: tuple[str, int], ws_url: str, api_url: str, session_ids: list[int], per_s: float):
        self.udp, self.ws_url, self.api_url, self.session_ids = udp, ws_url, api_url, session_ids
        self.per_s = per_s
        self.sent: Counter = Counter()
        self.cpu_s: dict[str, float] = {}
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._sender, args=(t,), daemon=True, name=f"hostile-{t.__name__}")
                         for t in (self._datagrams, self._websockets, self._rest)]  # fmt: skip

    def __enter__(self) -> HostileTraffic:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(10.0)

    def _sender(self, send) -> None:
        try:
            send()
        finally:
            self.cpu_s[send.__name__.lstrip("_")] = time.thread_time()

    def _paced(self, share: float):
        """Yield at ``share`` of ``per_s`` until stopped."""
        period_s = 1.0 / max(self.per_s * share, 1e-3)
        next_s = time.monotonic()
        while not self._stop.is_set():
            yield
            next_s += period_s
            self._stop.wait(max(0.0, next_s - time.monotonic()))

    def _datagrams(self) -> None:
        rng = np.random.default_rng(1)
        sockets = []
        for k in range(SOURCE_HOSTS):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind((f"127.0.0.{2 + k}", 0))
            except OSError:
                s.close()
                continue
            sockets.append(s)
        if not sockets:
            raise ArcoordError("no loopback source address to send hostile datagrams from")
        try:
            for _ in self._paced(0.9):
                s = sockets[int(rng.integers(0, len(sockets)))]
                if self.session_ids and rng.random() < 0.5:
                    data, kind = forged_datagram(rng, int(rng.choice(self.session_ids))), "forged_datagram"
                else:
                    data, kind = garbage_datagram(rng), "garbage_datagram"
                with contextlib.suppress(OSError):
                    s.sendto(data, self.udp)
                    self.sent[kind] += 1
        finally:
            for s in sockets:
                s.close()

    def _websockets(self) -> None:
        from websockets.sync.client import connect

        rng = np.random.default_rng(2)
        for _ in self._paced(0.05):
            try:
                with connect(self.ws_url, open_timeout=5, close_timeout=2, max_size=2**20) as ws:
                    ws.send(hostile_hello(rng))
                    with contextlib.suppress(Exception):
                        ws.recv(timeout=2)
                self.sent["ws_hello"] += 1
            except Exception as exc:  # the gateway closing on us is the point; count it as sent
                self.sent["ws_hello"] += 1
                log.debug("hostile WebSocket: %s", exc)

    def _rest(self) -> None:
        import httpx

        body = b"{" + b'"x": "' + b"A" * (2 << 20) + b'"}'  # 2 MiB: over the API's body limit too
        with httpx.Client(base_url=self.api_url, timeout=10.0) as client:
            for _ in self._paced(0.05):
                with contextlib.suppress(httpx.HTTPError):
                    client.post("/v1/devices?wait=true", content=body, headers={"content-type": "application/json"})
                    self.sent["rest_anonymous"] += 1


# -- the run ----------------------------------------------------------------------------------------------------


def _device_child(result_queue, reply: dict, sequence: str, minutes: float, fps: float) -> None:
    """One honest phone walking the sequence again and again at ``fps`` for ``minutes``: its frames' send times
    (s since its start) and whether each got a pose."""
    try:
        from arcoord.device.simulator.streamer import DeviceStreamer

        with DeviceStreamer(reply, sequence) as streamer:
            step = max(1, round(streamer.sequence.camera.rate_hz / fps))
            started, lap = time.monotonic(), 0
            while time.monotonic() - started < 60.0 * minutes:
                for i in range(0, streamer.lap_frames, step):
                    if time.monotonic() - started >= 60.0 * minutes:
                        break
                    streamer.send(i, lap=lap)
                lap += 1
            time.sleep(2.0)  # the last poses
            result = streamer.result(time.monotonic() - started)
        frames = [f for f in result.frames if f.sent_ns]
        t0 = min(f.sent_ns for f in frames)
        result_queue.put(("ok", os.getpid(), {
            "device": result.device, "sent_s": [(f.sent_ns - t0) * 1e-9 for f in frames],
            "answered": [f.pose is not None for f in frames], "reconnects": result.reconnects, "laps": lap,
        }))  # fmt: skip
    except BaseException as exc:
        result_queue.put(("error", os.getpid(), f"{type(exc).__name__}: {exc}"))


def _rss(pid: int) -> int | None:
    import psutil

    try:
        return psutil.Process(pid).memory_info().rss
    except psutil.Error:
        return None


def _scrape(url: str) -> dict[str, float]:
    """Prometheus text at ``url``: sample name with labels -> value."""
    import httpx

    out = {}
    with contextlib.suppress(httpx.HTTPError):
        for line in httpx.get(url, timeout=5.0).text.splitlines():
            if line and not line.startswith("#"):
                name, _, value = line.rpartition(" ")
                with contextlib.suppress(ValueError):
                    out[name] = float(value)
    return out


def run_soak(args) -> int:
    from arcoord.cli.live import ensure_sequences
    from arcoord.cli.output import make_console
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.orchestrator.stack import LocalStack

    console = make_console()
    for noisy in ("arcoord", "httpx", "uvicorn.error", "uvicorn.access", "websockets"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    sequence = ensure_sequences(1, 20.0, args.cache, console)[0]
    calibration = DeviceCalibration.of_sequence(read_euroc(sequence))
    run_dir = args.json.parent / f"{args.json.stem}-run"
    context = multiprocessing.get_context("spawn")
    result_queue = context.Queue()
    memory: dict[str, list[tuple[float, int]]] = {}
    queues: dict[str, float] = {}
    held: list[tuple[float, dict]] = []  # what the global map holds, over time
    with contextlib.ExitStack() as running:
        stack = running.enter_context(LocalStack(
            vocabulary=args.vocabulary, run_dir=run_dir, log_level="WARNING", gateway_metrics_port=0,
            selector_model="", max_devices=max(16, args.devices)))  # fmt: skip
        if args.record is not None:
            from arcoord.cli.coordination import MapRecorder
            from arcoord.common.bus import client_settings, open_session

            MapRecorder(running.enter_context(open_session(client_settings(stack.router))), args.record, SPACE)
        pids, replies = {"gateway": stack.gateway.pid, "router+orchestrator+hostile": os.getpid()}, {}
        for k in range(args.devices):
            device = f"phone{k}"
            reply = stack.register(SPACE, device, calibration, engines=args.engines)
            replies[device] = reply
            pids |= {f"{device}/{s['name']}": s["pid"] for s in reply["services"]}
        with stack.client() as client:
            globalmap = (client.get(f"/v1/spaces/{SPACE}").json().get("globalmap") or {}).get("pid")
        if globalmap:
            pids[f"{SPACE}/globalmap"] = globalmap
        gateway_metrics = f"http://127.0.0.1:{stack.gateway_metrics_port}/metrics"
        before = _scrape(gateway_metrics)
        console.print(f"stack up; {args.devices} devices ({args.engines}) for {args.minutes:g} min at {args.fps:g} "
                      f"FPS, {args.hostile_per_s:g} hostile messages/s")  # fmt: skip
        children = [context.Process(target=_device_child, args=(result_queue, replies[d], str(sequence),
                                                                args.minutes, args.fps), name=f"soak-{d}")
                    for d in replies]  # fmt: skip
        started = time.monotonic()
        for child in children:
            child.start()
        session_ids = [int(r["session_id"]) for r in replies.values()]
        results, errors = {}, []
        with HostileTraffic(("127.0.0.1", stack.udp_port), stack.ws_url, stack.api_url, session_ids,
                            args.hostile_per_s) as hostile:  # fmt: skip
            next_sample = started
            while len(results) + len(errors) < len(children):
                now = time.monotonic()
                if now >= next_sample:
                    next_sample += SAMPLE_INTERVAL_S
                    for name, pid in pids.items():
                        rss = _rss(pid)
                        if rss is not None:
                            memory.setdefault(name, []).append((now - started, rss))
                    with stack.client() as client:
                        space = client.get(f"/v1/spaces/{SPACE}").json()
                        status = space.get("status") or {}
                        held.append((now - started, {k: status.get(k) for k in GLOBALMAP_COUNTS}
                                     | {"maps": len(status.get("maps") or ())}))  # fmt: skip
                        services = [(SPACE, space.get("globalmap") or {})]
                        for device in replies:
                            detail = client.get(f"/v1/devices/{SPACE}/{device}").json()
                            services += [(device, service) for service in detail.get("services", [])]
                        for owner, service in services:
                            for key, value in ((service.get("stats") or {}).get("values") or {}).items():
                                # the queues, and what they dropped (not a counter's creation time)
                                if ("queue" in key or "dropped" in key) and "_created" not in key:
                                    name = f"{owner}/{service['name']}:{key}"
                                    queues[name] = max(queues.get(name, 0.0), value)
                    elapsed_min = (now - started) / 60.0
                    console.print(f"soak: {elapsed_min:.1f} of {args.minutes:g} min; hostile sent "
                                  f"{sum(hostile.sent.values()):,}")  # fmt: skip
                try:
                    status, _, payload = result_queue.get(timeout=1.0)
                except queue_module.Empty:
                    if not any(c.is_alive() for c in children) and result_queue.empty():
                        errors.append("a device process died without a result")
                    continue
                if status == "ok":
                    results[payload["device"]] = payload
                else:
                    errors.append(payload)
            sent = dict(hostile.sent)
            hostile_s = time.monotonic() - started
        after = _scrape(gateway_metrics)
        for child in children:
            child.join(10)
        with stack.client() as client:
            api_metrics = client.get("/metrics").text
    if errors:
        raise ArcoordError(f"a soak device failed: {errors[0]}")
    refused = {}
    for line in api_metrics.splitlines():
        if line.startswith("arcoord_orchestrator_api_refused_total{"):
            name, _, value = line.rpartition(" ")
            refused[name.removeprefix("arcoord_orchestrator_api_refused_total")] = float(value)
    counted = ("arcoord_gateway_datagrams_rejected_total", "arcoord_gateway_tokens_rejected_total",
               "arcoord_gateway_ws_messages_rejected_total")
    gateway_rejected = {k: after.get(k, 0.0) - before.get(k, 0.0) for k in set(after) | set(before)
                        if k.startswith(counted)}  # fmt: skip
    trend = memory_trend(memory)
    honest = {d: {"frames": len(r["sent_s"]), "answered_share": float(np.mean(r["answered"])),
                  "per_minute": per_minute_completion(np.asarray(r["sent_s"]), np.asarray(r["answered"]),
                                                      args.minutes),
                  "reconnects": r["reconnects"], "laps": r["laps"]} for d, r in results.items()}  # fmt: skip
    report = {
        "benchmark": "soak", "devices": args.devices, "minutes": args.minutes, "fps": args.fps,
        "engines": args.engines, "hostile_per_s": args.hostile_per_s, "hostile_sent": sent,
        "hostile_per_s_reached": sum(sent.values()) / max(hostile_s, 1e-9),
        "hostile_cpu_s": {k: round(v, 2) for k, v in sorted(hostile.cpu_s.items())},
        "gateway_rejected": {k: v for k, v in sorted(gateway_rejected.items()) if v},
        "api_refused": refused, "memory": trend, "queues_max": queues, "honest": honest,
        "targets": {"rss_within_10pct_after_first_minute": all(abs(m["growth_share"]) <= TARGETS["rss_growth_share"]
                                                               for m in trend.values())},  # fmt: skip
        "machine": reporting.machine(),
        "globalmap_samples": [(round(t, 1), counts) for t, counts in held],
        "memory_samples": {k: [(round(t, 1), r) for t, r in v] for k, v in memory.items()},
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    plot = args.plot or args.json.with_suffix(".png")
    _plot(memory, honest, plot)
    for name, m in trend.items():
        console.print(f"{name}: {m['after_warmup_mb']:.0f} -> {m['end_mb']:.0f} MB ({100 * m['growth_share']:+.1f} %)")
    for device, h in honest.items():
        console.print(f"{device}: {h['frames']} frames, {100 * h['answered_share']:.1f} % answered; per minute "
                      + " ".join(f"{100 * v:.0f}" for v in h["per_minute"]))  # fmt: skip
    console.print(f"hostile sent {sent} ({report['hostile_per_s_reached']:.0f}/s, its senders' CPU "
                  f"{sum(hostile.cpu_s.values()):.0f} s); gateway rejected {report['gateway_rejected']}; API refused "
                  f"{refused}")  # fmt: skip
    console.print(f"wrote {args.json} and {plot}")
    return 0


def _plot(memory: dict, honest: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 5))
    colours = plt.get_cmap("tab20")  # a colour each: the default cycle repeats after ten services
    for i, (name, series) in enumerate(sorted(memory.items())):
        t, rss = np.array(series, float).T
        ax0.plot(t / 60.0, rss / 2**20, label=name, color=colours(i % 20))
    ax0.axvline(WARMUP_S / 60.0, color="k", linestyle="--", linewidth=1)
    ax0.set_xlabel("minutes")
    ax0.set_ylabel("resident memory (MB)")
    ax0.set_title("every service's memory")
    ax0.legend(fontsize=6)
    for device, h in honest.items():
        ax1.plot(np.arange(len(h["per_minute"])) + 0.5, 100 * np.asarray(h["per_minute"]), marker="o", label=device)
    ax1.set_xlabel("minute")
    ax1.set_ylabel("frames answered (%)")
    ax1.set_ylim(0, 105)
    ax1.set_title("honest devices beside hostile traffic")
    ax1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
