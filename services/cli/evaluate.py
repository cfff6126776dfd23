"""``arcoord eval``: accuracy of an estimated trajectory against ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from arcoord.cli.output import make_console
from arcoord.common.datasets import SENSORS, load_trajectory
from arcoord.common.errors import TrajectoryError
from arcoord.common.metrics import ALIGN_METHODS, DELTA_UNITS, Alignment, evaluate


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate an estimated trajectory against ground truth (ATE, RPE, completion)",
        description="Associate, align and compare an estimated trajectory with ground truth. "
        "GT and EST are TUM files, or EuRoC ground truth (a sequence folder, its mav0 folder or a csv).",
    )
    parser.add_argument("--gt", type=Path, required=True, help="ground-truth trajectory")
    parser.add_argument(
        "--gt-sensor", choices=SENSORS, default="body",
        help="for a EuRoC folder: score against the body (IMU) poses or the camera's (cam0) at its frame stamps",
    )
    parser.add_argument("--est", type=Path, required=True, help="estimated trajectory")
    parser.add_argument("--align", choices=ALIGN_METHODS, default="se3", help="alignment of the estimate (default se3)")
    parser.add_argument("--delta", type=float, default=10, help="RPE pair distance (default 10)")
    parser.add_argument("--delta-unit", choices=DELTA_UNITS, default="frames", help="unit of --delta (default frames)")
    parser.add_argument("--max-diff", type=float, default=0.01, metavar="S",
                        help="max stamp difference for association, seconds (default 0.01)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the report as JSON")
    parser.add_argument("--plot", type=Path, metavar="FILE.png", help="write a top-view and error plot")
    parser.set_defaults(func=run)


def _fmt(value: float | None, unit: str = "", digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}f}{unit}"


def _stats_row(table: Table, name: str, stats: dict[str, Any] | None, unit: str) -> None:
    if stats is None:
        table.add_row(name, "-", "-", "-", "-", "-")
        return
    table.add_row(name, *(_fmt(stats[k]) for k in ("rmse", "mean", "median", "max")), unit)


def print_report(report: dict[str, Any], console: Console) -> None:
    assoc, alignment = report["association"], report["alignment"]
    console.print(
        f"matched {assoc['matched']} of {assoc['est_poses']} estimated poses "
        f"({assoc['gt_poses']} ground-truth poses, max diff {assoc['max_diff_s']} s); "
        f"alignment {alignment['method']}, scale {alignment['scale']:.4f}"
    )
    table = Table(title="trajectory errors", title_justify="left")
    for column in ("metric", "rmse", "mean", "median", "max", "unit"):
        table.add_column(column, justify="left" if column in ("metric", "unit") else "right")
    _stats_row(table, "ATE translation", report["ate"]["translation_m"], "m")
    _stats_row(table, "ATE rotation", report["ate"]["rotation_deg"], "deg")
    rpe = report["rpe"]
    _stats_row(table, "RPE translation", None if rpe is None else rpe["translation_m"], "m")
    _stats_row(table, "RPE rotation", None if rpe is None else rpe["rotation_deg"], "deg")
    if rpe is None:
        table.caption = "RPE: trajectory too short for the delta"
    else:
        table.caption = f"RPE over {rpe['delta']:g} {rpe['delta_unit']}, {rpe['pairs']} pairs"
    console.print(table)

    comp, scale, jump = report["completion"], report["scale_error"], report["largest_jump"]
    summary = Table(show_header=False, box=None, pad_edge=False)
    summary.add_column(style="bold")
    summary.add_column()
    summary.add_row("completion", _fmt(100.0 * comp["coverage"], " %", 1) + " of the ground-truth time span")
    summary.add_row("first pose", _fmt(comp["time_to_first_pose_s"], " s", 3) + " after ground-truth start")
    summary.add_row("scale (sim3 fit)", "-" if scale is None else f"{scale['scale']:.4f} (error {scale['error']:.4f})")
    if jump is not None:
        summary.add_row("largest jump", f"{jump['translation_m']:.4f} m, {jump['rotation_deg']:.3f} deg")
    console.print(summary)


def run(args: argparse.Namespace) -> int:
    gt = load_trajectory(args.gt, sensor=args.gt_sensor)
    est = load_trajectory(args.est)
    report = evaluate(gt, est, align=args.align, delta=args.delta, delta_unit=args.delta_unit, max_diff_s=args.max_diff)
    report = {"gt": str(args.gt), "est": str(args.est), **report}
    console = make_console()
    print_report(report, console)
    if args.json is not None:
        try:
            args.json.write_text(json.dumps(report, indent=2) + "\n")
        except OSError as exc:
            raise TrajectoryError(f"cannot write {args.json}: {exc}") from None
        console.print(f"report written to {args.json}")
    if args.plot is not None:
        from arcoord.common.plots import plot_evaluation  # matplotlib only when a plot is asked for

        est_aligned = Alignment.from_dict(report["alignment"]).apply(est)
        plot_evaluation(gt, est_aligned, report, args.plot)
        console.print(f"plot written to {args.plot}")
    return 0
