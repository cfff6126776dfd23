"""``arcoord bench globalmap``: a space's recorded keyframes and engine poses replayed into the global map alone.

The global map runs as its own process (``python -m arcoord.globalmap``, with a store file and the vocabulary) on
an in-process Zenoh router; this process replays a recording (``arcoord bench coordination --record``) as
``--devices`` devices for ``--minutes``, paced by the frames' capture stamps. Device k replays the recording's
device k mod n, starting ``--stagger`` seconds after the previous replica of it, and walks its path again and
again (each lap continues the same engine map: frame numbers, keyframe ids and stamps go on), as a person walking
a room for minutes does. Every 10 s the global map's resident memory and CPU time are sampled. Reported: the
retrieval's latency (its Prometheus histogram: p50, p99), the work per keyframe, CPU per keyframe, memory from
minute 5 to the end, what it holds. JSON, and a PNG of memory and held keyframes over time.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from arcoord.cli import reporting
from arcoord.common.errors import ArcoordError

SPACE = "replay"


def add_parser(sub) -> None:
    p = sub.add_parser("globalmap", help="recorded keyframe streams replayed into the global map alone: its cost")
    p.add_argument("--recording", type=Path, nargs="+", required=True, help="files of `bench coordination --record`")
    p.add_argument("--devices", type=int, default=12)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--stagger", type=float, default=7.0, help="seconds between replicas of one recorded device")
    p.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None, help="PNG (default: beside the JSON)")
    p.set_defaults(func=run_globalmap_bench)


def load_streams(paths: list[Path]) -> list[list[tuple[int, str, object]]]:
    """Per recorded device: its samples (capture stamp, kind, message) in stamp order."""
    from arcoord.cli.recording import read_recording
    from arcoord.common import keys
    from arcoord.common.pb import bus_pb2

    streams: dict[tuple[int, str], list] = defaultdict(list)
    for n, path in enumerate(paths):
        for _, key, payload in read_recording(path):
            _, device, rest = keys.parse_device_key(key)
            kind = rest.split("/", 1)[0]
            message = (bus_pb2.Keyframe if kind == "keyframe" else bus_pb2.EnginePose).FromString(payload)
            streams[(n, device)].append((int(message.header.capture_stamp_ns), kind, message))
    if not streams:
        raise ArcoordError(f"{', '.join(map(str, paths))}: no samples recorded")
    return [sorted(v, key=lambda s: s[0]) for _, v in sorted(streams.items())]


def lapped(stream, device: str, start_s: float, minutes: float):
    """(time from the start, key, payload) of one replica: the recorded device walking its path lap after lap."""
    from arcoord.common import keys

    first, last = stream[0][0], stream[-1][0]
    lap_ns = last - first + 33_000_000
    frames = max(int(m.header.frame_seq) for _, _, m in stream) + 1
    keyframe_ids = max((int(m.keyframe_id) for _, k, m in stream if k == "keyframe"), default=0) + 1
    lap = 0
    while True:
        for stamp, kind, message in stream:
            t = start_s + (lap * lap_ns + stamp - first) * 1e-9
            if t > minutes * 60:
                return
            out = type(message)()
            out.CopyFrom(message)
            out.header.space, out.header.device = SPACE, device
            out.header.frame_seq = message.header.frame_seq + lap * frames
            out.header.capture_stamp_ns = message.header.capture_stamp_ns + lap * lap_ns
            if kind == "keyframe":
                out.keyframe_id = message.keyframe_id + lap * keyframe_ids
                key = keys.keyframe(SPACE, device, out.engine)
            else:
                key = keys.engine_pose(SPACE, device, out.engine)
            yield t, key, out.SerializeToString()
        lap += 1


def histogram_quantile(values: dict[str, float], name: str, q: float) -> float | None:
    """A quantile of a Prometheus histogram from its cumulative buckets (linear within a bucket)."""
    buckets = sorted((float(k.split('le="')[1].split('"')[0]), v) for k, v in values.items()
                     if k.startswith(name + "_bucket") and 'le="+Inf"' not in k)  # fmt: skip
    total = next((v for k, v in values.items() if k.startswith(name + "_count")), 0.0)
    if not total:
        return None
    target, previous_le, previous_count = q * total, 0.0, 0.0
    for le, count in buckets:
        if count >= target:
            share = (target - previous_count) / max(count - previous_count, 1e-9)
            return previous_le + share * (le - previous_le)
        previous_le, previous_count = le, count
    return buckets[-1][0] if buckets else None


def run_globalmap_bench(args: argparse.Namespace) -> int:
    import heapq

    import psutil
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from arcoord.cli.output import make_console
    from arcoord.cli.vocab import ensure_vocabulary
    from arcoord.common.bus import client_settings, open_router, open_session
    from arcoord.common.control import stats, wait_healthy
    from arcoord.common.net import free_port
    from arcoord.orchestrator.processes import ChildProcess

    console = make_console()
    ensure_vocabulary(args.vocabulary, console)
    streams = load_streams(args.recording)
    run_dir = Path(tempfile.mkdtemp(prefix="arcoord-bench-globalmap-"))
    router = f"tcp/127.0.0.1:{free_port()}"
    grpc_port = free_port()
    samples: list[dict] = []
    with open_router(router):
        env = {"ARCOORD_SPACE": SPACE, "ARCOORD_HOST": "127.0.0.1", "ARCOORD_GRPC_PORT": str(grpc_port),
               "ARCOORD_BUS__MODE": "client", "ARCOORD_BUS__CONNECT": router, "ARCOORD_LOG_LEVEL": "WARNING",
               "ARCOORD_STORE_PATH": str(run_dir / "globalmap.sqlite"),
               "ARCOORD_VOCABULARY": str(args.vocabulary)}  # fmt: skip
        process = ChildProcess("globalmap", sys.executable, "arcoord.globalmap", env, run_dir / "globalmap.log")
        address = f"127.0.0.1:{grpc_port}"
        try:
            wait_healthy(address, timeout_s=60)
            gm = psutil.Process(process.pid)
            replicas = [lapped(streams[k % len(streams)], f"p{k:02d}", (k // len(streams)) * args.stagger,
                               args.minutes) for k in range(args.devices)]  # fmt: skip
            merged = heapq.merge(*replicas, key=lambda s: s[0])
            with open_session(client_settings(router)) as bus, Progress(
                TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=console, transient=True
            ) as progress:  # fmt: skip
                what = f"replaying {args.devices} devices for {args.minutes:g} min"
                task = progress.add_task(what, total=args.minutes * 60)
                time.sleep(0.5)
                start = time.monotonic()
                next_sample, sent, behind = 0.0, 0, []
                for t, key, payload in merged:
                    now = time.monotonic() - start
                    if t > now:
                        time.sleep(t - now)
                    else:
                        behind.append(now - t)
                    bus.put(key, payload)
                    sent += 1
                    if t >= next_sample:
                        next_sample += 10.0
                        samples.append({"t_s": round(t, 1), "rss_mb": gm.memory_info().rss / 2**20,
                                        "cpu_s": sum(gm.cpu_times()[:2]), "sent": sent})  # fmt: skip
                        progress.update(task, completed=t)
                time.sleep(3.0)
            values = stats(address, timeout_s=30).values
            samples.append({"t_s": round(time.monotonic() - start, 1), "rss_mb": gm.memory_info().rss / 2**20,
                            "cpu_s": sum(gm.cpu_times()[:2]), "sent": sent})  # fmt: skip
        finally:
            process.stop(5.0)
    report = summarise(args, values, samples, behind)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    plot_path = plot(report, args.plot or args.json.with_suffix(".png"))
    console.print(
        f"global map, {args.devices} devices, {args.minutes:g} min: retrieval p50 "
        f"{1e3 * (report['retrieval_s']['p50'] or 0):.1f} ms, p99 {1e3 * (report['retrieval_s']['p99'] or 0):.1f} ms; "
        f"per keyframe p50 "
        f"{1e3 * (report['keyframe_s']['p50'] or 0):.1f} ms, p99 {1e3 * (report['keyframe_s']['p99'] or 0):.1f} ms; "
        f"CPU {report['cpu_ms_per_keyframe']:.1f} ms a keyframe; RSS {report['rss_mb_at_5_min']:.0f} -> "
        f"{report['rss_mb_at_end']:.0f} MB ({100 * report['rss_growth_5_to_end']:+.1f} %); "
        f"{report['keyframes_dropped']:.0f} keyframes dropped"
    )  # fmt: skip
    console.print(f"wrote {args.json} and {plot_path}")
    return 0


def summarise(args, values: dict[str, float], samples: list[dict], behind: list[float]) -> dict:
    def total(prefix: str) -> float:
        return sum(v for k, v in values.items() if k.startswith(prefix))

    def events(name: str) -> float:
        return sum(v for k, v in values.items() if k.startswith("arcoord_globalmap_events_total") and f'"{name}"' in k)

    keyframes = total("arcoord_globalmap_keyframes_total")
    at5 = min(samples, key=lambda s: abs(s["t_s"] - min(300.0, samples[-1]["t_s"] / 2)))
    end = samples[-1]
    return {
        "benchmark": "globalmap",
        "command": reporting.command_line("globalmap", args),
        "machine": reporting.machine(),
        "devices": args.devices, "minutes": args.minutes,
        "keyframes_received": keyframes,
        "keyframes_dropped": total("arcoord_globalmap_keyframes_dropped_total"),
        "keyframes_culled": events("keyframes_culled"), "revisit_nodes": events("revisit_nodes"),
        "nodes_folded": events("nodes_folded"),
        "nodes": total("arcoord_globalmap_nodes"), "keyframes_held": total("arcoord_globalmap_keyframes_held"),
        "matches_accepted": events("matches_accepted"), "merges": events("merges"),
        "retrieval_s": {q: histogram_quantile(values, "arcoord_globalmap_retrieval_seconds", v)
                        for q, v in (("p50", 0.5), ("p99", 0.99))},
        "keyframe_s": {q: histogram_quantile(values, "arcoord_globalmap_keyframe_seconds", v)
                       for q, v in (("p50", 0.5), ("p99", 0.99))},
        "cpu_ms_per_keyframe": 1e3 * (end["cpu_s"] - samples[0]["cpu_s"]) / max(keyframes, 1),
        "rss_mb_at_5_min": at5["rss_mb"], "rss_mb_at_end": end["rss_mb"],
        "rss_growth_5_to_end": end["rss_mb"] / at5["rss_mb"] - 1.0,
        "replay_behind_s": {"p50": float(np.median(behind)) if behind else 0.0,
                            "max": float(np.max(behind)) if behind else 0.0},
        "samples": samples,
        "targets": {"retrieval_p99_under_20ms": (histogram_quantile(values, "arcoord_globalmap_retrieval_seconds",
                                                                   0.99) or 1.0) < 0.020,
                    "rss_growth_under_5pct_from_minute_5": end["rss_mb"] / at5["rss_mb"] - 1.0 < 0.05},
    }  # fmt: skip


def plot(report: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = report["samples"]
    t = [x["t_s"] / 60 for x in s]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(t, [x["rss_mb"] for x in s], label="resident memory (MB)")
    ax.axvline(5, color="k", linestyle="--", linewidth=1)
    ax.set_xlabel("minutes")
    ax.set_ylabel("MB")
    ax2 = ax.twinx()
    cpu = np.diff([x["cpu_s"] for x in s], prepend=s[0]["cpu_s"]) / np.maximum(np.diff([x["t_s"] for x in s],
                                                                                        prepend=0.0), 1e-9)  # fmt: skip
    ax2.plot(t, cpu, color="C1", label="CPU (cores)")
    ax2.set_ylabel("cores")
    ax.set_title(f"global map alone, {report['devices']} devices replayed: memory and CPU")
    fig.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
