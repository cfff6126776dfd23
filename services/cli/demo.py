"""``arcoord demo``: two phones in one space through the real-time stack end to end, printing what it measured.

On an embedded default: an ORB vocabulary trained on rendered views (built once, cached), two 20 s handheld walks
in one rendered room (the second starting 2 s after the first; rendered once, cached), then the local stack
(in-process Zenoh router, gateway, orchestrator API) with both devices registered in one space: per device its
decoder, engines (``--engines``, vio by default) and selector, and the space's global map, each a process of its
own, on an authenticated bus by default (mutual TLS on every link, a router ruled for each device and for the
space: ``--bus``). Both simulated phones stream H.264 and IMU in real time and get their poses back, placed in the
space's frame once the global map has aligned them; each hosts an anchor 1.5 m ahead of its camera a second after
it is placed, and shows the other's. Printed: latency per stage (p50/p95/p99), end to end, CPU per frame per
service, each returned trajectory's ATE against the exact ground truth, then per device its time from first overlap
to alignment, its alignment error and the world error of the anchor the other hosted. Everything started is stopped
before it returns.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from arcoord.cli.coordination import BUS_HELP, BUS_MODES
from arcoord.cli.live import SELECTOR_MODEL_HELP

BUS_WORDS = {"plain": "a plain bus", "tls": "a bus of mutual TLS",
             "tenants": "a bus of mutual TLS with a router ruled for each device and space"}


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("demo", help="two phones of one space through the real-time stack, end to end")
    parser.add_argument("--out", type=Path, default=Path("data/demo"), help="report, plots, returned trajectories")
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each streamed walk")
    parser.add_argument("--devices", type=int, default=2, help="phones in the space")
    parser.add_argument("--engines", default="vio", help="engines of each device: a preset or a,b")
    parser.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    parser.add_argument("--cache", type=Path, default=Path("data/sequences"), help="rendered walks (reused)")
    parser.add_argument("--selector-model", default="shipped", help=SELECTOR_MODEL_HELP)
    parser.add_argument("--bus", choices=sorted(BUS_MODES), default="tenants", help=BUS_HELP)
    parser.set_defaults(func=run)


def latency_report(streams: dict, devices, coordination: dict) -> dict:
    """What ``live.print_report`` prints, from the devices' own records of their frames and poses."""
    from arcoord.cli import live
    from arcoord.common.stages import stage_table, summarise_ms

    headers, e2e, per_device = [], [], {}
    frames = sum(r.frames_sent for r in streams.values())
    poses = sum(r.poses_received for r in streams.values())
    for d in devices:
        result = streams[d.name]
        headers += [f.pose.header for f in result.frames if f.pose is not None]
        latencies = result.latencies_ms
        e2e += latencies.tolist()
        per_device[d.name] = {
            "frames_sent": result.frames_sent, "poses_received": result.poses_received,
            "end_to_end": summarise_ms(latencies), "end_to_end_samples_ms": np.round(latencies, 2).tolist(),
            "within_100ms_share": float(np.mean(latencies <= live.DISPLAY_BUDGET_MS)) if latencies.size else 0.0,
            "accuracy": live._evaluate(d.folder, result.trajectory()),
            "engines": coordination.get("engines", {}).get(d.name, {}),
        }  # fmt: skip
    return {
        "devices": len(devices), "frames_sent": frames, "poses_received": poses,
        "frames_dropped_share": 1.0 - poses / max(frames, 1),
        "within_100ms_share": float(np.mean(np.asarray(e2e) <= live.DISPLAY_BUDGET_MS)) if e2e else 0.0,
        "end_to_end": summarise_ms(e2e),
        "stages": stage_table(headers), "cpu_ms_per_frame": coordination["cpu_ms_per_frame"], "per_device": per_device,
    }  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from arcoord.cli import coordination as coord
    from arcoord.cli import live
    from arcoord.cli.output import make_console
    from arcoord.cli.vocab import ensure_vocabulary
    from arcoord.orchestrator.backends.base import engines_of

    console = make_console()
    model, selector = live.selector_model_option(args.selector_model, engines_of(args.engines))
    args.out.mkdir(parents=True, exist_ok=True)
    spent = ensure_vocabulary(args.vocabulary, console)
    if spent:
        console.print(f"ORB vocabulary trained on rendered views in {spent:.1f} s: {args.vocabulary}")
    scene = live.ensure_scene(args.devices, args.seconds, args.cache, console)
    devices = coord.read_scene(scene)
    console.print(f"streaming {args.devices} phones ({args.seconds:.0f} s each, 640x480 at 30 FPS, {args.engines}) "
                  f"of one space through the local stack, on {BUS_WORDS[args.bus]} ...")  # fmt: skip
    run_dir = Path(tempfile.mkdtemp(prefix="arcoord-demo-"))
    # each phone's clock off the server's (the gateway estimates offset and drift from its pings)
    clocks = {d.name: ((250.0, 40.0) if i % 2 == 0 else (-130.0, -25.0)) for i, d in enumerate(devices)}
    options = SimpleNamespace(vocabulary=args.vocabulary, engines=args.engines, seconds=0.0, rejoin_seconds=0.0,
                              frame_timeout=3.0, clocks=clocks, bus=args.bus)  # fmt: skip
    for noisy in ("arcoord", "httpx", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    result = coord.run_mode("realtime", devices, options, console, model, run_dir)
    figure, streams = result.pop("_records"), result.pop("_streams")
    result.pop("_raw")
    report = latency_report(streams, devices, result)
    report.update(engines=args.engines, selector=selector, command="arcoord demo", coordination=result)
    live.print_report(report, console)
    coord.print_mode("realtime", result, console)
    for d in devices:
        r = result["devices"][d.name]
        others = [(a, seen[d.name]) for a, seen in result["anchors"].items()
                  if d.name in seen and not seen[d.name]["host"]]  # fmt: skip
        err = r["alignment_error_m"]
        aligned = ("not aligned" if r["first_aligned_s"] is None else
                   f"aligned {r['time_to_alignment_s']:.2f} s after its first overlap; alignment error "
                   f"{100 * err.get('p50', np.nan):.1f} cm median, "
                   f"{100 * err.get('max', np.nan):.1f} cm max")  # fmt: skip
        anchor = "; ".join(f"the anchor {a} the other hosted shows {100 * v['error_m']['p50']:.1f} cm from where it "
                           f"was put (median, {100 * v['error_m']['max']:.1f} max)" for a, v in others
                           if v["error_m"].get("n")) or "no anchor of the other shown"  # fmt: skip
        console.print(f"{d.name}: {aligned}; {anchor}")
    live.write_report(report, args.out / "demo.json")
    plot = live.plot_report(report, args.out / "demo.png")
    space_plot = coord.plot({"realtime": figure}, args.out / "demo-space.png", "demo")
    for name, stream in streams.items():
        stream.write_tum(args.out / f"{name}_returned.tum")
        stream.write_tum(args.out / f"{name}_global.tum", local=False)
    console.print(f"wrote {args.out / 'demo.json'}, {plot}, {space_plot} and the returned trajectories in {args.out}; "
                  f"service logs in {run_dir}")  # fmt: skip
    return 0
