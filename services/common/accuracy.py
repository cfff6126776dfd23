"""Accuracy of live engine output against ground truth: the per-engine report and the oracle selector.

Pure: per-frame engine outputs in, JSON-ready dicts out. An engine's output is scored the way an AR
app would live with it:

* its local frame changes with each map epoch, so every epoch is aligned on its own (SE3 on the
  frames flagged metric: scale is not aligned away; Sim3 on all valid frames beside it); errors are
  pooled over epochs;
* completion counts the frames after the first valid pose that have a valid pose;
* the largest jump is the worst frame-to-frame step error inside an epoch (a new epoch announces
  its frame change, so its first step is not a jump);
* the oracle takes, for each window of ``window`` frames, the engine with the lower mean
  ground-truth error there (an ideal selector), and scores the errors it collects;
* the relative oracle takes, for each window, the engine whose motion across it is the truest: the
  ideal selector that chains the chosen engine's motion, as arcoord's selector (and the paper's SIA,
  which predicts RPE) does; it does not inherit an engine's drift from before the window;
* an engine's contribution is the oracle of all engines against the oracle of the others alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from arcoord.common.errors import TrajectoryError
from arcoord.common.metrics import align, associate, largest_jump, rpe
from arcoord.common.trajectory import Trajectory

MIN_EPOCH_POSES = 10  # an epoch with fewer valid poses is not aligned (its frames count as missing)


@dataclass(frozen=True, eq=False)
class EngineRun:
    """One engine's output on one sequence, one row per frame fed (stamps on the sequence's clock)."""

    engine: str
    stamps_ns: np.ndarray  # (N,) int64, every frame fed, in order
    valid: np.ndarray  # (N,) bool: a pose came back and was valid
    T_local_body: np.ndarray  # (N, 4, 4), NaN where not valid
    metric: np.ndarray  # (N,) bool
    epochs: np.ndarray  # (N,) int64 (-1 where no pose came back)
    states: tuple[str, ...]  # per frame ("" where no pose came back)
    processing_ms: np.ndarray  # (N,) float, NaN where no pose came back

    def __post_init__(self):
        n = len(self.stamps_ns)
        shapes = (len(self.valid), len(self.T_local_body), len(self.metric), len(self.epochs), len(self.states),
                  len(self.processing_ms))  # fmt: skip
        if any(s != n for s in shapes):
            raise TrajectoryError(f"engine run {self.engine}: per-frame arrays of lengths {(n, *shapes)}")


def _pct(values: np.ndarray, q: float) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.percentile(values, q)) if values.size else None


def _share(part: np.ndarray, whole: np.ndarray) -> float | None:
    """``part``'s share of ``whole``'s squared error (None where ``whole`` has none)."""
    total = float(np.sum(whole**2))
    return float(np.sum(part**2)) / total if total > 0.0 else None


def _rmse(errors: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(errors**2))) if errors.size else None


def aligned_errors(gt: Trajectory, run: EngineRun, frames: np.ndarray, method: str) -> tuple[np.ndarray, dict]:
    """Per-frame translation error (m; NaN where not scored) with each epoch's ``frames`` aligned on their own.

    Returns the errors and per-epoch details (alignment scale, poses, largest jump, RPE inputs).
    """
    errors = np.full(len(run.stamps_ns), np.nan)
    details: dict[int, dict[str, Any]] = {}
    for epoch in np.unique(run.epochs[frames]):
        idx = np.flatnonzero(frames & (run.epochs == epoch))
        if idx.size < MIN_EPOCH_POSES:
            continue
        est = Trajectory.from_poses(run.stamps_ns[idx], run.T_local_body[idx])
        gt_m, est_m = associate(gt, est, max_diff_s=0.01)
        if len(est_m) < MIN_EPOCH_POSES:
            continue
        try:
            alignment = align(gt_m, est_m, method)
        except TrajectoryError:  # degenerate (a frozen pose, a straight line): the epoch's frames stay unscored
            continue
        est_a = alignment.apply(est_m)
        kept = np.searchsorted(run.stamps_ns, est_m.stamps_ns)
        errors[kept] = np.linalg.norm(est_a.positions_m - gt_m.positions_m, axis=1)
        jump = largest_jump(gt_m, est_a)
        details[int(epoch)] = {"poses": len(est_m), "scale": float(alignment.scale), "gt": gt_m, "est": est_a,
                               "jump_m": jump.translation_m, "jump_deg": jump.rotation_deg}  # fmt: skip
    return errors, details


def _rpe(details: dict, delta: int) -> dict[str, float | None]:
    """RPE over ``delta`` frames pooled over the epochs long enough for it (pairs never span two epochs).

    Every overlapping pair (i, i + delta) counts (evo's ``--all_pairs``), not only evo's default
    non-overlapping ones, whose sample depends on the frame a run starts at: on room1 through the
    stack, the selector's output (vio's poses exactly, from one frame later) scored 0.483 cm against
    vio's 0.461 with those, the same to 0.1 % with all pairs.
    """
    t, r = [], []
    for d in details.values():
        if len(d["est"]) > delta:
            result = rpe(d["gt"], d["est"], delta=delta, all_pairs=True)
            t.append(result.translation_m.errors)
            r.append(result.rotation_deg.errors)
    if not t:
        return {"translation_m_rmse": None, "rotation_deg_rmse": None}
    return {"translation_m_rmse": _rmse(np.concatenate(t)), "rotation_deg_rmse": _rmse(np.concatenate(r))}


def engine_report(gt: Trajectory, run: EngineRun, rpe_delta: int = 10) -> dict[str, Any]:
    """Every figure of one engine on one sequence (see the module docstring), JSON-ready."""
    n = len(run.stamps_ns)
    t0 = int(run.stamps_ns[0]) if n else 0
    valid_idx = np.flatnonzero(run.valid)
    metric_frames = run.valid & run.metric
    se3_errors, se3_details = aligned_errors(gt, run, metric_frames, "se3")
    sim3_errors, sim3_details = aligned_errors(gt, run, run.valid, "sim3")
    first = int(valid_idx[0]) if valid_idx.size else None
    first_metric = np.flatnonzero(metric_frames)
    scored = np.isfinite(se3_errors)
    metric_scales = [d["scale"] for d in aligned_errors(gt, run, metric_frames, "sim3")[1].values()]
    jumps = [d["jump_m"] for d in se3_details.values()] or [d["jump_m"] for d in sim3_details.values()]
    states: dict[str, int] = {}
    for s in run.states:
        states[s or "none"] = states.get(s or "none", 0) + 1
    return {
        "engine": run.engine,
        "frames": n,
        "poses_returned": int(np.count_nonzero(run.epochs >= 0)),
        "valid": int(valid_idx.size),
        "metric": int(np.count_nonzero(metric_frames)),
        "epochs": len(set(run.epochs[run.valid].tolist())),
        "states": states,
        "time_to_first_pose_s": None if first is None else (int(run.stamps_ns[first]) - t0) / 1e9,
        "time_to_metric_s": (int(run.stamps_ns[first_metric[0]]) - t0) / 1e9 if first_metric.size else None,
        "completion_after_init": None if first is None else float(np.mean(run.valid[first:])),
        "ate_se3_metric_m": _rmse(se3_errors[scored]),
        "ate_se3_scored_share": float(np.mean(scored[first:])) if first is not None else 0.0,
        "ate_sim3_m": _rmse(sim3_errors[np.isfinite(sim3_errors)]),
        "scale_error": float(max(abs(1.0 - s) for s in metric_scales)) if metric_scales else None,
        "rpe_10_frames": _rpe(se3_details or sim3_details, rpe_delta),
        "largest_jump_m": float(max(jumps)) if jumps else None,
        "ms_per_frame_p50": _pct(run.processing_ms, 50),
        "ms_per_frame_p95": _pct(run.processing_ms, 95),
    }


@dataclass(frozen=True, eq=False)
class OracleErrors:
    """Per-frame errors of one sequence: each engine's (metric SE3, per epoch; NaN: not scored) and the oracle's."""

    engines: tuple[str, ...]
    errors_m: np.ndarray  # (E, N)
    picked_m: np.ndarray  # (N,) the chosen engine's error, NaN where no engine qualified
    chosen: np.ndarray  # (N,) index of the chosen engine, -1 where none


def oracle_errors(gt: Trajectory, runs: list[EngineRun], window: int = 10) -> OracleErrors:
    """For each window of ``window`` frames, the engine with the lowest mean error over the frames it scored
    (if it scored at least half of them), and the errors that choice collects."""
    if not runs:
        raise TrajectoryError("the oracle needs at least one engine run")
    n = len(runs[0].stamps_ns)
    if any(len(r.stamps_ns) != n or not np.array_equal(r.stamps_ns, runs[0].stamps_ns) for r in runs):
        raise TrajectoryError("the oracle needs every engine run on the same frames")
    errors = np.vstack([aligned_errors(gt, r, r.valid & r.metric, "se3")[0] for r in runs])  # (E, N)
    return _window_choice(tuple(r.engine for r in runs), errors, window)


def _window_choice(engines: tuple[str, ...], errors: np.ndarray, window: int) -> OracleErrors:
    """The absolute oracle's choice on per-frame errors (E, N): per window the lowest mean (see ``oracle_errors``)."""
    n = errors.shape[1]
    chosen = np.full(n, -1)
    for start in range(0, n, window):
        block = errors[:, start : start + window]
        scored = np.isfinite(block)
        enough = scored.sum(axis=1) >= max(1, block.shape[1] // 2)
        sums = np.where(scored, block, 0.0).sum(axis=1)
        means = np.where(enough, sums / np.maximum(scored.sum(axis=1), 1), np.inf)
        if np.isfinite(means).any():
            chosen[start : start + window] = int(np.argmin(means))
    picked = np.array([errors[c, k] if c >= 0 else np.nan for k, c in enumerate(chosen)])
    return OracleErrors(engines, errors, picked, chosen)


def relative_oracle_errors(gt: Trajectory, runs: list[EngineRun], window: int = 10) -> OracleErrors:
    """For each non-overlapping window of ``window`` frames, each engine's error in its motion across it, and
    the engine of the lowest. Entries are windows, not frames.

    The error is the translation of (G_i^-1 G_j)^-1 (T_i^-1 T_j) (m; body frame, so no alignment), scored
    where both ends are metric poses of one epoch inside the ground truth's span.
    """
    if not runs:
        raise TrajectoryError("the oracle needs at least one engine run")
    stamps = runs[0].stamps_ns
    if any(len(r.stamps_ns) != len(stamps) or not np.array_equal(r.stamps_ns, stamps) for r in runs):
        raise TrajectoryError("the oracle needs every engine run on the same frames")
    starts = np.arange(0, len(stamps) - window, window)
    inside = (stamps >= gt.stamps_ns[0]) & (stamps <= gt.stamps_ns[-1])
    G = np.full((len(stamps), 4, 4), np.nan)
    if inside.any():
        G[inside] = gt.interpolate(stamps[inside]).poses()
    i, j = starts, starts + window
    errors = np.full((len(runs), len(starts)), np.nan)
    for k, r in enumerate(runs):
        ok = r.valid & r.metric
        usable = ok[i] & ok[j] & (r.epochs[i] == r.epochs[j]) & inside[i] & inside[j]
        if usable.any():
            a, b = i[usable], j[usable]
            G_rel = np.linalg.inv(G[a]) @ G[b]
            T_rel = np.linalg.inv(r.T_local_body[a]) @ r.T_local_body[b]
            errors[k, usable] = np.linalg.norm((np.linalg.inv(G_rel) @ T_rel)[:, :3, 3], axis=1)
    return _lowest_choice(tuple(r.engine for r in runs), errors)


def _lowest_choice(engines: tuple[str, ...], errors: np.ndarray) -> OracleErrors:
    """The relative oracle's choice on per-window errors (E, W): the lowest of each window."""
    scored = np.isfinite(errors).any(axis=0)
    chosen = np.where(scored, np.argmin(np.where(np.isfinite(errors), errors, np.inf), axis=0), -1)
    picked = np.where(scored, errors[np.maximum(chosen, 0), np.arange(errors.shape[1])], np.nan)
    return OracleErrors(engines, errors, picked, chosen)


def _against_best(errors_m: np.ndarray, picked_m: np.ndarray, engines: tuple[str, ...]) -> dict[str, Any]:
    """The engine of lowest RMSE over its own scored frames, and the oracle's RMSE on those same frames."""
    overall = {e: _rmse(errors_m[i][np.isfinite(errors_m[i])]) for i, e in enumerate(engines)}
    ranked = sorted((v, k) for k, v in overall.items() if v is not None)
    best_ate, best = ranked[0] if ranked else (None, None)
    scored = np.isfinite(picked_m)
    on_best = np.isfinite(errors_m[engines.index(best)]) & scored if best is not None else scored
    oracle_on_best = _rmse(picked_m[on_best])
    return {
        "engines_ate_m": overall,
        "best_single": best,
        "best_single_ate_m": best_ate,
        "best_single_scored_share": float(np.mean(on_best)) if picked_m.size else 0.0,
        "ate_on_best_frames_m": oracle_on_best,
        "gain": None if oracle_on_best is None or not best_ate else float(1.0 - oracle_on_best / best_ate),
    }


def oracle_report(gt: Trajectory, runs: list[EngineRun], window: int = 10) -> dict[str, Any]:
    """The ideal per-window selector over ``runs`` (same frames): its ATE against each engine's alone.

    The best single engine is the one of lowest ATE over its own scored frames; ``gain`` is
    1 - (the oracle's RMSE on those same frames) / (that ATE), so neither side gains from frames the
    other does not score. ``ate_m`` is the oracle's RMSE over every frame it scored.
    """
    o = oracle_errors(gt, runs, window)
    scored = np.isfinite(o.picked_m)
    return {
        "window_frames": window,
        "ate_m": _rmse(o.picked_m[scored]),
        "scored_share": float(np.mean(scored)) if scored.size else 0.0,
        "windows_won": {e: int(np.count_nonzero(o.chosen[::window] == i)) for i, e in enumerate(o.engines)},
        **_against_best(o.errors_m, o.picked_m, o.engines),
    }


def oracle_contributions(full: list[OracleErrors], without: dict[str, list[OracleErrors]]) -> dict[str, Any]:
    """What each engine adds to an oracle over a suite: the oracle of all engines against that of the others
    alone (``without[engine]``, the same sequences), pooled, on the entries the others' oracle scored.

    ``gain`` is 1 - RMSE(all) / RMSE(others); ``won_share`` the share of those entries where the engine's
    error is below the others' oracle (it wins what the others lose); ``gain_where_it_scored`` the gain on
    the entries the engine itself scored (an engine metric late can win nothing before);
    ``others_unscored_share`` the share of the others' oracle's squared error on the entries the engine did not
    score (what no accuracy of its own could win back, unless it scored earlier).
    """
    picked = np.concatenate([o.picked_m for o in full])
    out: dict[str, Any] = {}
    for engine, rest in without.items():
        others = np.concatenate([o.picked_m for o in rest])
        if others.shape != picked.shape:
            raise TrajectoryError(f"the oracle without {engine} is not on the same entries")
        k = full[0].engines.index(engine)
        own = np.concatenate([o.errors_m[k] for o in full])
        both = np.isfinite(others) & np.isfinite(picked)
        where = both & np.isfinite(own)
        r_all, r_others = _rmse(picked[both]), _rmse(others[both])
        w_all, w_others = _rmse(picked[where]), _rmse(others[where])
        out[engine] = {
            "entries": int(np.count_nonzero(both)),
            "oracle_m": r_all,
            "others_oracle_m": r_others,
            "gain": None if r_all is None or not r_others else float(1.0 - r_all / r_others),
            "won_share": float(np.mean(own[both] < others[both])) if both.any() else None,
            "entries_it_scored": int(np.count_nonzero(where)),
            "gain_where_it_scored": None if w_all is None or not w_others else float(1.0 - w_all / w_others),
            "others_unscored_share": _share(others[both & ~np.isfinite(own)], others[both]),
        }
    return out


def suite_oracles(sequences: list[tuple[Trajectory, list[EngineRun]]], window: int = 10) -> dict[str, Any]:
    """Both oracles over a suite (each sequence's ground truth and engine runs, the same engines on each), each
    with every engine's contribution when there are two or more."""
    out: dict[str, Any] = {}
    kinds = (("absolute", oracle_errors, lambda e, err: _window_choice(e, err, window)),
             ("relative", relative_oracle_errors, _lowest_choice))  # fmt: skip
    for kind, errors_of, choose in kinds:
        full = [errors_of(gt, runs, window) for gt, runs in sequences]
        report = suite_oracle_report(full)
        report["window_frames"] = window
        engines = full[0].engines
        if len(engines) > 1:
            # each engine's errors do not depend on the others: the oracle without one chooses among the rest
            without = {}
            for k, e in enumerate(engines):
                keep = [i for i in range(len(engines)) if i != k]
                without[e] = [choose(tuple(engines[i] for i in keep), o.errors_m[keep]) for o in full]
            report["added_by"] = oracle_contributions(full, without)
        out[kind] = report
    return out


def relative_oracle_report(gt: Trajectory, runs: list[EngineRun], window: int = 10) -> dict[str, Any]:
    """The relative oracle over ``runs`` on one sequence (see ``relative_oracle_errors``): its RMSE over the
    windows it scored, the windows each engine won, and the same comparison with the best single engine as
    ``oracle_report`` (on the windows that engine scored)."""
    o = relative_oracle_errors(gt, runs, window)
    scored = np.isfinite(o.picked_m)
    return {
        "window_frames": window,
        "windows": int(scored.size),
        "error_m": _rmse(o.picked_m[scored]),
        "scored_share": float(np.mean(scored)) if scored.size else 0.0,
        "windows_won": {e: int(np.count_nonzero(o.chosen == i)) for i, e in enumerate(o.engines)},
        **_against_best(o.errors_m, o.picked_m, o.engines),
    }


def suite_oracle_report(per_sequence: list[OracleErrors]) -> dict[str, Any]:
    """The oracle over a whole suite: every sequence's frames pooled, against the best engine of the suite.

    The best engine is the one of lowest RMSE over all the frames it scored in every sequence (the same
    engines must run on each); the oracle's errors are the per-sequence choices.
    """
    if not per_sequence:
        raise TrajectoryError("a suite oracle needs at least one sequence")
    engines = per_sequence[0].engines
    if any(o.engines != engines for o in per_sequence):
        raise TrajectoryError("a suite oracle needs the same engines on every sequence")
    errors = np.hstack([o.errors_m for o in per_sequence])
    picked = np.concatenate([o.picked_m for o in per_sequence])
    scored = np.isfinite(picked)
    return {"sequences": len(per_sequence), "frames": int(picked.size), "ate_m": _rmse(picked[scored]),
            "scored_share": float(np.mean(scored)), **_against_best(errors, picked, engines)}  # fmt: skip
