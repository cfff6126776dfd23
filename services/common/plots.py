"""Figures of an evaluation: top view of estimate against ground truth, and the error over time.

Uses matplotlib's object API with the Agg canvas (no pyplot state, no window), so it is safe
in services, threads and tests.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter, LogLocator

from arcoord.common.errors import TrajectoryError
from arcoord.common.metrics import associate
from arcoord.common.trajectory import NS_PER_S, Trajectory

log = logging.getLogger(__name__)


def plot_evaluation(gt: Trajectory, est_aligned: Trajectory, report: dict[str, Any], path_png: str | Path) -> Path:
    """Write a PNG: x-y view (ground truth black) and translational error over time.

    ``est_aligned`` is the estimate already mapped into the ground truth's frame (whole or
    associated); errors are taken at the stamps associated with ``report``'s max_diff_s.
    """
    path_png = Path(path_png)
    assoc = report.get("association", {})
    gt_m, est_m = associate(
        gt, est_aligned, max_diff_s=assoc.get("max_diff_s", 0.01), offset_s=assoc.get("offset_s", 0.0)
    )
    errors_m = np.linalg.norm(est_m.positions_m - gt_m.positions_m, axis=1)
    t0_ns = int(gt.stamps_ns[0])

    fig = Figure(figsize=(11, 4.8), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax_xy, ax_err = fig.subplots(1, 2, width_ratios=[1, 1.3])

    ax_xy.plot(est_aligned.positions_m[:, 0], est_aligned.positions_m[:, 1], color="tab:blue", lw=1.4,
               label="estimate")
    ax_xy.plot(gt.positions_m[:, 0], gt.positions_m[:, 1], color="black", lw=0.8, label="ground truth")
    ax_xy.plot(*gt.positions_m[0, :2], "o", color="black", ms=5)
    ax_xy.set_xlabel("x (m)")
    ax_xy.set_ylabel("y (m)")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.grid(True, alpha=0.3)
    ax_xy.legend(loc="best", fontsize="small")
    ax_xy.set_title("top view")

    t_s = (est_m.stamps_ns - t0_ns) / NS_PER_S
    ax_err.plot(t_s, errors_m, color="tab:red", lw=0.9)
    rmse = float(np.sqrt(np.mean(errors_m**2)))
    ax_err.axhline(rmse, color="gray", ls="--", lw=0.8, label=f"RMSE {rmse:.3f} m")
    ax_err.set_xlabel("time since ground-truth start (s)")
    ax_err.set_ylabel("translational error (m)")
    ax_err.set_xlim(0.0, max(gt.duration_s, float(t_s[-1]) if t_s.size else 0.0) or 1.0)
    ax_err.set_ylim(bottom=0.0)
    ax_err.grid(True, alpha=0.3)
    ax_err.legend(loc="upper left", fontsize="small")
    ax_err.set_title("absolute translational error")

    ate_rmse = report.get("ate", {}).get("translation_m", {}).get("rmse", rmse)
    method = report.get("alignment", {}).get("method", "?")
    scale = report.get("alignment", {}).get("scale", 1.0)
    title = f"ATE RMSE {ate_rmse:.3f} m  (alignment {method}"
    title += f", scale {scale:.3f})" if method == "sim3" else ")"
    fig.suptitle(title)
    try:
        fig.savefig(path_png)
    except OSError as exc:
        raise TrajectoryError(f"cannot write plot {path_png}: {exc}") from None
    log.debug("wrote %s", path_png)
    return path_png


def plot_selector_report(
    calibration: dict[str, list[dict]], trajectories: dict[str, dict], path_png: str | Path
) -> Path:
    """Write a PNG of a selector evaluation: predicted against actual error per engine (binned, log-log), and
    each held-out sequence's ATE for the selected output, each engine and the oracle."""
    path_png = Path(path_png)
    fig = Figure(figsize=(12, 4.8), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax_cal, ax_ate = fig.subplots(1, 2, width_ratios=[1, 1.4])
    lo, hi = np.inf, 0.0
    for engine, bins in calibration.items():
        pred = np.array([b["predicted_m"] for b in bins]) * 100
        actual = np.array([b["actual_m"] for b in bins]) * 100
        if pred.size:
            ax_cal.plot(pred, actual, "o-", label=engine)
            lo, hi = min(lo, pred.min(), actual.min()), max(hi, pred.max(), actual.max())
    if hi > 0:
        ax_cal.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="calibrated")
        ax_cal.set_xscale("log")
        ax_cal.set_yscale("log")
        for axis in (ax_cal.xaxis, ax_cal.yaxis):
            axis.set_major_formatter(FormatStrFormatter("%g"))
            axis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
            axis.set_minor_formatter(FormatStrFormatter("%g"))
    ax_cal.set_xlabel("predicted RPE over 10 frames (cm, bin mean)")
    ax_cal.set_ylabel("actual (cm, bin mean)")
    ax_cal.set_title("confidence calibration, held-out frames")
    ax_cal.legend(fontsize=8)
    sequences = list(trajectories)
    labels = list(next(iter(trajectories.values()))) if trajectories else []
    width = 0.8 / max(len(labels), 1)
    for k, label in enumerate(labels):
        values = [(trajectories[s][label].get("ate_m") or np.nan) * 100 for s in sequences]
        ax_ate.bar(np.arange(len(sequences)) + k * width, values, width, label=label)
    ax_ate.set_xticks(np.arange(len(sequences)) + 0.4 - width / 2, sequences)
    ax_ate.set_ylabel("SE3 ATE (cm)")
    ax_ate.set_yscale("log")
    ax_ate.set_title("held-out sequences")
    ax_ate.legend(fontsize=8)
    fig.savefig(path_png)
    return path_png
