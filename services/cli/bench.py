"""``arcoord bench``: benchmarks that write JSON (speed targets live here, not in unit tests)."""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import yaml

from arcoord.cli.live import SELECTOR_MODEL_HELP


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="benchmarks; each writes a JSON report")
    sub = parser.add_subparsers(dest="bench_command", required=True)
    render = sub.add_parser("render", help="synthetic rendering speed at 640x480, with and without motion blur")
    render.add_argument("--seconds", type=float, default=60.0, help="length of each rendered sequence")
    render.add_argument("--trajectory", default="walk")
    render.add_argument("--cores", type=int, default=1, help="pin the process (and llvmpipe) to this many cores")
    render.add_argument(
        "--modes",
        nargs="*",
        default=["no-blur", "blur", "blur+rolling-shutter"],
        choices=["ideal", "no-blur", "blur", "blur+rolling-shutter"],
    )
    render.add_argument("--json", type=Path, required=True)
    render.set_defaults(func=run_render)

    latency = sub.add_parser("latency", help="the real-time stack with simulated devices: latency per stage, CPU")
    latency.add_argument("--devices", type=int, default=1)
    latency.add_argument("--seconds", type=float, default=20.0, help="length of each device's stream")
    latency.add_argument("--engines", default="orbslam3-mono", help="engines preset of every device")
    latency.add_argument("--blur", choices=["on", "off"], default="on", help="motion blur in the rendered walks")
    latency.add_argument("--clock-offset-ms", type=float, default=250.0, help="simulated device clock offset")
    latency.add_argument("--clock-drift-ppm", type=float, default=40.0, help="simulated device clock drift")
    latency.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    latency.add_argument("--selector-model", default="shipped", help=SELECTOR_MODEL_HELP)
    latency.add_argument("--cache", type=Path, default=Path("data/sequences"), help="rendered walks (reused)")
    latency.add_argument("--json", type=Path, required=True)
    latency.add_argument("--plot", type=Path, default=None, help="PNG (default: beside the JSON)")
    latency.set_defaults(func=run_latency)

    from arcoord.cli.accuracy import add_parser as add_accuracy
    from arcoord.cli.coordination import add_parser as add_coordination
    from arcoord.cli.globalmap_bench import add_parser as add_globalmap
    from arcoord.cli.kube_bench import add_parser as add_kubernetes
    from arcoord.cli.placement_bench import add_parser as add_placement
    from arcoord.cli.pool_bench import add_parser as add_pool
    from arcoord.cli.soak import add_parser as add_soak

    add_accuracy(sub)
    add_coordination(sub)
    add_globalmap(sub)
    add_kubernetes(sub)
    add_placement(sub)
    add_pool(sub)
    add_soak(sub)


def _photometry(mode: str):
    from arcoord.device.synth.photometric import Photometry

    return {
        "ideal": Photometry.ideal(),
        "no-blur": Photometry(motion_blur=False),
        "blur": Photometry(),
        "blur+rolling-shutter": Photometry(rolling_shutter_s=0.02),
    }[mode]


def run_render(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, synthesize

    cores = sorted(os.sched_getaffinity(0))[: max(1, args.cores)]
    os.sched_setaffinity(0, cores)
    os.environ["LP_NUM_THREADS"] = str(len(cores))  # llvmpipe's rasteriser threads, read at context creation
    report = {
        "benchmark": "render",
        "machine": {"cpus": os.cpu_count(), "cores_used": len(cores), "python": platform.python_version()},
        "resolution": [640, 480],
        "trajectory": args.trajectory,
        "seconds": args.seconds,
        "modes": {},
    }
    with Progress(
        "[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()
    ) as bar:
        for mode in args.modes:
            task = bar.add_task(mode, total=None)
            config = SynthConfig(
                devices=(DeviceSpec(trajectory=args.trajectory, seconds=args.seconds),), photometry=_photometry(mode)
            )
            out = Path(tempfile.mkdtemp(prefix="arcoord-bench-render-"))
            try:
                t0 = time.perf_counter()
                cpu0 = time.process_time()
                results = synthesize(config, out / "seq", progress=lambda d, n: bar.update(task, completed=d, total=n))
                wall = time.perf_counter() - t0
                cpu = time.process_time() - cpu0
                frames = results[0].frames
                size = sum(f.stat().st_size for f in (out / "seq").rglob("*") if f.is_file())
                meta = yaml.safe_load((out / "seq" / "arcoord.yaml").read_text())
            finally:
                shutil.rmtree(out, ignore_errors=True)
            report["modes"][mode] = {
                "frames": frames,
                "wall_s": round(wall, 2),
                "cpu_s": round(cpu, 2),
                "fps": round(frames / wall, 2),
                "ms_per_frame": round(1000 * wall / frames, 2),
                "bytes_per_frame": int(size / frames),
                "exposure_samples_mean": round(meta["exposure_samples"]["mean"], 2),
                "exposure_samples_max": meta["exposure_samples"]["max"],
            }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2))
    for mode, row in report["modes"].items():
        print(
            f"{mode:22s} {row['frames']} frames  {row['wall_s']:7.1f} s  {row['fps']:6.1f} frames/s  "
            f"{row['ms_per_frame']:6.1f} ms/frame  ({len(cores)} core)"
        )
    print(f"wrote {args.json}")
    return 0


def run_latency(args: argparse.Namespace) -> int:
    """``arcoord bench latency``: JSON with p50/p95/p99 per stage, drops, the 100 ms share, CPU per frame."""
    from arcoord.cli.live import (
        DeviceRun,
        ensure_sequences,
        plot_report,
        print_report,
        run_live,
        selector_model_option,
        write_report,
    )
    from arcoord.cli.output import make_console
    from arcoord.cli.vocab import ensure_vocabulary

    console = make_console()
    if args.devices < 1:
        raise SystemExit("--devices must be at least 1")
    from arcoord.orchestrator.backends.base import engines_of

    # an unknown preset or a missing model fails before any work
    model, selector = selector_model_option(args.selector_model, engines_of(args.engines))
    ensure_vocabulary(args.vocabulary, console)
    sequences = ensure_sequences(args.devices, args.seconds, args.cache, console, blur=args.blur == "on")
    devices = [
        DeviceRun(f"phone{i + 1}", path, args.clock_offset_ms * (i + 1), args.clock_drift_ppm * (-1) ** i)
        for i, path in enumerate(sequences)
    ]
    run_dir = Path(tempfile.mkdtemp(prefix="arcoord-bench-"))
    report = run_live(devices, args.engines, args.vocabulary, run_dir, console, selector_model=model)
    report["selector"] = selector
    report["command"] = "arcoord bench latency " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in sorted(vars(args).items()) if k not in ("func", "bench_command")
    )
    write_report(report, args.json)
    plot = plot_report(report, args.plot or args.json.with_suffix(".png"))
    print_report(report, console)
    console.print(f"wrote {args.json} and {plot}; stack logs in {run_dir}")
    return 0
