"""``arcoord demo``: the real-time path end to end on one simulated phone, printing what it measured.

On an embedded default: an ORB vocabulary trained on rendered views (built once, cached), a 20 s
handheld walk rendered with blur, auto-exposure and noise (cached), then the local stack (in-process
Zenoh router, gateway, orchestrator API) with one registered device, whose decoder, two engines side by
side (vio and ORB-SLAM3 mono-inertial: ``--engines`` picks others) and selector run as processes of their
own. A simulated phone (own process, clock offset 250 ms and
drift 40 ppm) streams H.264 and IMU in real time and receives its poses. Printed: latency per stage
(p50/p95/p99), end to end, CPU per frame per service, the returned trajectory's ATE against the exact
ground truth, and each engine's own live poses scored the same way. Everything started is stopped before it returns.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from arcoord.cli.live import SELECTOR_MODEL_HELP


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("demo", help="the real-time stack end to end with one simulated phone")
    parser.add_argument("--out", type=Path, default=Path("data/demo"), help="report, plot, returned trajectory")
    parser.add_argument("--seconds", type=float, default=20.0, help="length of the streamed walk")
    parser.add_argument("--engines", default="orbslam3+vio", help="engines of the device: a preset or a,b")
    parser.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    parser.add_argument("--cache", type=Path, default=Path("data/sequences"), help="rendered walks (reused)")
    parser.add_argument("--selector-model", default="shipped", help=SELECTOR_MODEL_HELP)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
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
    (sequence,) = live.ensure_sequences(1, args.seconds, args.cache, console)
    console.print(f"streaming {sequence.name} ({args.seconds:.0f} s, 640x480 at 30 FPS) through the local stack ...")
    run_dir = Path(tempfile.mkdtemp(prefix="arcoord-demo-"))
    device = live.DeviceRun("phone1", sequence, clock_offset_ms=250.0, clock_drift_ppm=40.0)
    report = live.run_live(
        [device], args.engines, args.vocabulary, run_dir, console, space="demo", selector_model=model
    )
    report["selector"] = selector
    report["command"] = "arcoord demo"
    live.write_report(report, args.out / "demo.json")
    plot = live.plot_report(report, args.out / "demo.png")
    live.print_report(report, console)
    (run_dir / "phone1_returned.tum").replace(args.out / "returned.tum")
    console.print(f"wrote {args.out / 'demo.json'}, {plot} and {args.out / 'returned.tum'}; service logs in {run_dir}")
    return 0
