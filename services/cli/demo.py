"""``arcoord demo``: the main job end to end on a generated sequence, printing what it measured.

Until the real-time stack lands, the demo runs the offline chain it will stand on: build an ORB
vocabulary from rendered views (once, cached), render a handheld sequence with blur, auto-exposure
and noise, track it with ORB-SLAM3 mono-inertial (in its own process), and score the returned
trajectories against the exact ground truth with the project's evaluation library.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

VOCAB_TRAINING_VIEWS = 240


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("demo", help="render a sequence, track it with ORB-SLAM3, report accuracy")
    parser.add_argument("--out", type=Path, default=Path("data/demo"))
    parser.add_argument("--trajectory", default="walk")
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument("--vocabulary", type=Path, default=None, help="ORB vocabulary (default: build into --out)")
    parser.set_defaults(func=run)


def ensure_vocabulary(path: Path, console) -> float:
    """Build the ORB vocabulary at ``path`` from rendered views unless it exists; returns seconds spent."""
    if path.is_file():
        return 0.0
    from arcoord.cli.vocab import build_vocabulary, image_loaders

    t0 = time.perf_counter()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.txt")
    build_vocabulary(image_loaders([], with_skimage=False, rendered=VOCAB_TRAINING_VIEWS), tmp, console)
    tmp.rename(path)
    return time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.common.metrics import Alignment, evaluate
    from arcoord.common.plots import plot_evaluation
    from arcoord.common.trajectory import write_tum
    from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, synthesize
    from arcoord.engines.orbslam3.offline import run_orbslam3_isolated

    console = Console()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    vocab_path = args.vocabulary or out / "orb_vocabulary.txt"
    timings["vocabulary_build_s"] = round(ensure_vocabulary(vocab_path, console), 1)

    seq_dir = out / f"{args.trajectory}_{int(args.seconds)}s"
    if not (seq_dir / "arcoord.yaml").is_file():
        config = SynthConfig(devices=(DeviceSpec(trajectory=args.trajectory, seconds=args.seconds, seed=7),))
        t0 = time.perf_counter()
        with Progress(console=console) as bar:
            task = bar.add_task(f"rendering {args.trajectory} ({args.seconds:.0f} s, 640x480, blur + noise)")
            synthesize(
                config, seq_dir.with_suffix(".partial"), progress=lambda d, n: bar.update(task, completed=d, total=n)
            )
        seq_dir.with_suffix(".partial").rename(seq_dir)
        timings["render_s"] = round(time.perf_counter() - t0, 1)
    sequence = read_euroc(seq_dir)
    timings["render_fps"] = round(len(sequence) / timings["render_s"], 1) if "render_s" in timings else None

    console.print(
        f"tracking {len(sequence)} frames with ORB-SLAM3 mono-inertial at camera rate (own process, "
        f"its output in {out / 'orbslam3.log'}) ..."
    )
    t0 = time.perf_counter()
    live, final = run_orbslam3_isolated(sequence, vocab_path, log_path=out / "orbslam3.log", mode="mono_inertial")
    timings["orbslam3_s"] = round(time.perf_counter() - t0, 1)
    gt_cam = sequence.camera_trajectory()

    import numpy as np

    reports = {}
    rows = []
    live_traj = live.trajectory()
    for name, est in (("final (bundle-adjusted)", final), ("live (per frame)", live_traj)):
        if est is None or len(est) < 12:
            rows.append((name, None))
            continue
        se3 = evaluate(gt_cam, est, align="se3")
        sim3 = evaluate(gt_cam, est, align="sim3")
        reports[name] = {"se3": se3, "sim3": sim3}
        rows.append((name, (se3, sim3)))
    if final is not None and len(final) >= 12:
        write_tum(out / "orbslam3_final.txt", final)
        aligned = Alignment.from_dict(reports["final (bundle-adjusted)"]["sim3"]["alignment"]).apply(final)
        plot_evaluation(gt_cam, aligned, reports["final (bundle-adjusted)"]["sim3"], out / "orbslam3_final.png")
    ms = 1000 * live.track_time_s
    summary = {
        "sequence": str(seq_dir),
        "frames": len(sequence),
        "timings": timings,
        "orbslam3_vocabulary_load_s": round(live.load_time_s, 2),
        "orbslam3_ms_per_frame": {
            "p50": round(float(np.percentile(ms, 50)), 1),
            "p95": round(float(np.percentile(ms, 95)), 1),
        },
        "tracked_share": round(float(live.pose_valid.mean()), 3),
        "imu_initialised_share": round(float(live.imu_initialized.mean()), 3),
        "reports": reports,
    }
    (out / "demo.json").write_text(json.dumps(summary, indent=2, default=float))

    table = Table(title=f"ORB-SLAM3 mono-inertial on {seq_dir.name} ({len(sequence)} frames, exact ground truth)")
    for col in ("trajectory", "poses", "ATE SE3 (m)", "ATE Sim3 (m)", "scale", "RPE 10f (m)", "largest jump (m)"):
        table.add_column(col, justify="right")
    for name, rep in rows:
        if rep is None:
            table.add_row(name, "none", "-", "-", "-", "-", "-")
            continue
        se3, sim3 = rep
        rpe = se3["rpe"]["translation_m"]["rmse"] if se3.get("rpe") else float("nan")
        table.add_row(
            name,
            str(se3["association"]["matched"]),
            f"{se3['ate']['translation_m']['rmse']:.3f}",
            f"{sim3['ate']['translation_m']['rmse']:.3f}",
            f"{sim3['alignment']['scale']:.3f}",
            f"{rpe:.3f}",
            f"{se3['largest_jump']['translation_m']:.3f}",
        )
    console.print(table)
    console.print(
        f"tracked {summary['tracked_share']:.0%} of frames, IMU initialised on {summary['imu_initialised_share']:.0%}; "
        f"ORB-SLAM3 {summary['orbslam3_ms_per_frame']['p50']} ms/frame p50, "
        f"{summary['orbslam3_ms_per_frame']['p95']} p95; vocabulary load {summary['orbslam3_vocabulary_load_s']} s"
    )
    console.print(f"timings: {timings}; report {out / 'demo.json'}, plot {out / 'orbslam3_final.png'}")
    return 0
