"""Trajectory accuracy metrics: association, alignment, ATE, RPE, completion, scale, jumps.

Association, Umeyama alignment, ATE and RPE follow evo 1.38 (``evo.core.sync``,
``PosePath3D.align`` / ``align_origin``, ``metrics.APE`` / ``RPE``, ``filters``) so that the
numbers equal evo's; every function is vectorised numpy and evo is not imported. The 4-DoF
"yaw" alignment follows OpenVINS's ``ov_eval::AlignTrajectory::align_posyaw``.

Conventions: ``gt`` and ``est`` are ``Trajectory`` objects of T_ref_body; functions named for a
pair of trajectories other than ``associate`` and ``completion`` take associated pairs (equal
length, pose i of one matched with pose i of the other). An alignment maps the estimate's frame
into the ground truth's: p_gt ~= R (s p_est) + t.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from arcoord.common.errors import TrajectoryError
from arcoord.common.geometry import make_transform, rotation_angle_rad, rotation_fitting
from arcoord.common.trajectory import NS_PER_S, Trajectory

log = logging.getLogger(__name__)

ALIGN_METHODS = ("se3", "sim3", "yaw", "origin", "none")
DELTA_UNITS = ("frames", "m")


# ----------------------------------------------------------------------------------------------
# Statistics


@dataclass(frozen=True, eq=False)
class ErrorStats:
    """Summary of an error array, with the statistics evo reports (std is the population std)."""

    errors: np.ndarray
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float

    @classmethod
    def from_errors(cls, errors: np.ndarray) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64)
        if e.ndim != 1 or e.size == 0:
            raise TrajectoryError("no errors to summarise")
        squared = e * e
        return cls(
            errors=e,
            rmse=math.sqrt(float(np.mean(squared))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            sse=float(np.sum(squared)),
        )

    def to_dict(self, include_errors: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "rmse": self.rmse,
            "mean": self.mean,
            "median": self.median,
            "std": self.std,
            "min": self.min,
            "max": self.max,
            "sse": self.sse,
            "count": int(self.errors.size),
        }
        if include_errors:
            out["errors"] = self.errors.tolist()
        return out


# ----------------------------------------------------------------------------------------------
# Association


def match_indices(
    stamps_1_ns: np.ndarray, stamps_2_ns: np.ndarray, max_diff_ns: int, offset_2_ns: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """evo's ``matching_time_indices`` on sorted integer stamps, vectorised.

    Each stamp of the first list is matched to the nearest stamp of the second (shifted by
    ``offset_2_ns``) within ``max_diff_ns``; on a tie the earlier one wins. Several stamps of
    the first list may match the same stamp of the second, as in evo.
    """
    s1 = np.asarray(stamps_1_ns, dtype=np.int64)
    s2 = np.asarray(stamps_2_ns, dtype=np.int64) + np.int64(offset_2_ns)
    if s1.size == 0 or s2.size == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    upper = np.minimum(np.searchsorted(s2, s1, side="right"), s2.size - 1)
    diff_ub = s2[upper] - s1  # negative only when s1 lies past the last stamp
    has_lower = upper > 0
    diff_lb = np.where(has_lower, s1 - s2[np.maximum(upper - 1, 0)], np.iinfo(np.int64).max)
    in_range = (s1 >= s2[0] - max_diff_ns) & (s1 <= s2[-1] + max_diff_ns)
    take_upper = (diff_ub <= max_diff_ns) & (diff_ub < diff_lb)
    take_lower = ~take_upper & (diff_lb <= max_diff_ns) & (diff_lb <= diff_ub)
    matched = in_range & (take_upper | take_lower)
    idx_1 = np.flatnonzero(matched)
    idx_2 = np.where(take_upper, upper, upper - 1)[matched]
    return idx_1, idx_2.astype(np.intp)


def _keep_closest_per_target(idx_1: np.ndarray, idx_2: np.ndarray, abs_diff: np.ndarray) -> np.ndarray:
    """Boolean mask keeping, for each repeated idx_2, the pair with the smallest time difference."""
    if idx_2.size < 2 or np.all(np.diff(idx_2) > 0):
        return np.ones(idx_2.size, dtype=bool)
    order = np.lexsort((idx_1, abs_diff, idx_2))
    first = np.ones(order.size, dtype=bool)
    first[1:] = idx_2[order][1:] != idx_2[order][:-1]
    keep = np.zeros(idx_2.size, dtype=bool)
    keep[order[first]] = True
    return keep


def associate(
    gt: Trajectory, est: Trajectory, max_diff_s: float = 0.01, offset_s: float = 0.0
) -> tuple[Trajectory, Trajectory]:
    """Pair poses by nearest stamp, as ``evo.core.sync.associate_trajectories`` (nearest_time).

    As in evo, the trajectory with fewer poses drives (the estimate when both have as many):
    each of its poses takes the nearest pose of the other within ``max_diff_s``, after adding
    ``offset_s`` to the estimate's stamps; each keeps its own stamps. Stamps are compared in
    integer ns, exactly; evo compares float seconds, whose round-off (~0.2 us at Unix-epoch
    stamps) can decide an exact tie or a difference of exactly ``max_diff_s`` either way. One
    deliberate difference: where evo would pair two driving poses with the
    same pose of the other trajectory (possible only where the denser one has a gap), only the
    closer pair is kept, so no pose is counted twice.
    """
    max_diff_ns = int(round(max_diff_s * NS_PER_S))
    offset_ns = int(round(offset_s * NS_PER_S))
    est_longer = len(est) > len(gt)
    if est_longer:
        idx_gt, idx_est = match_indices(gt.stamps_ns, est.stamps_ns, max_diff_ns, offset_ns)
        idx_short, idx_long = idx_gt, idx_est
    else:
        idx_est, idx_gt = match_indices(est.stamps_ns, gt.stamps_ns, max_diff_ns, -offset_ns)
        idx_short, idx_long = idx_est, idx_gt
    if idx_gt.size == 0:
        raise TrajectoryError(
            f"no matching stamps between ground truth and estimate within {max_diff_s} s (time offset {offset_s} s)"
        )
    abs_diff = np.abs(gt.stamps_ns[idx_gt] - (est.stamps_ns[idx_est] + offset_ns))
    keep = _keep_closest_per_target(idx_short, idx_long, abs_diff)
    if not keep.all():
        log.debug("dropped %d pairs that reused a pose", int((~keep).sum()))
    return gt.select(idx_gt[keep]), est.select(idx_est[keep])


def _check_pair(gt: Trajectory, est: Trajectory, min_poses: int = 1) -> None:
    if len(gt) != len(est):
        raise TrajectoryError(f"trajectories must be associated (same number of poses), got {len(gt)} and {len(est)}")
    if len(gt) < min_poses:
        raise TrajectoryError(f"need at least {min_poses} associated poses, got {len(gt)}")


# ----------------------------------------------------------------------------------------------
# Alignment


@dataclass(frozen=True, eq=False)
class Alignment:
    """T_gt_est (rigid 4x4) and scale s such that an estimated position p maps to R (s p) + t."""

    T_gt_est: np.ndarray
    scale: float
    method: str

    def apply(self, est: Trajectory) -> Trajectory:
        if self.method == "none":
            return est
        return est.transformed(self.T_gt_est, self.scale)

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "T_gt_est": np.asarray(self.T_gt_est).tolist(), "scale": float(self.scale)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Alignment:
        return cls(np.asarray(data["T_gt_est"], dtype=np.float64), float(data["scale"]), str(data["method"]))


def _umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """evo's ``umeyama_alignment`` on (N, 3) points: R, t, c with y ~= c R x + t."""
    n = x.shape[0]
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    sigma_x = float(np.sum(xc * xc)) / n
    cov = (yc.T @ xc) / n
    r, d = rotation_fitting(cov)
    if np.count_nonzero(np.abs(d) > np.finfo(d.dtype).eps) < 2:
        raise TrajectoryError("degenerate positions (all equal or collinear): cannot align by Umeyama")
    c = float(np.sum(d)) / sigma_x if with_scale else 1.0
    return r, mean_y - c * (r @ mean_x), c


def _rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _best_yaw(M: np.ndarray) -> float:
    """Yaw maximising trace(Rz(theta) @ M) (OpenVINS ``get_best_yaw``)."""
    return math.atan2(M[0, 1] - M[1, 0], M[0, 0] + M[1, 1])


def _align_yaw(gt: Trajectory, est: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """4-DoF fit (yaw about z, translation) of positions, as OpenVINS's ``align_posyaw``."""
    if len(gt) == 1:  # OpenVINS's posyawsingle: yaw from the first orientations
        theta = _best_yaw(est.rotations[0] @ gt.rotations[0].T)
        R = _rot_z(theta)
        return R, gt.positions_m[0] - R @ est.positions_m[0]
    x, y = est.positions_m, gt.positions_m
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    R = _rot_z(_best_yaw((x - mean_x).T @ (y - mean_y)))
    return R, mean_y - R @ mean_x


def align(gt: Trajectory, est: Trajectory, method: str = "se3", n_to_align: int = -1) -> Alignment:
    """Fit the transform from the estimate's frame to the ground truth's on associated poses.

    se3 / sim3: Umeyama on positions, as evo ``align(correct_scale=False / True, n=n_to_align)``;
    yaw: rotation about the world z axis and translation (for gravity-aligned frames; OpenVINS
    posyaw, its single-pose variant when ``n_to_align == 1``); origin: first poses coincide
    (evo ``align_origin``); none: identity. ``n_to_align`` counts poses from the start, -1 = all.
    """
    if method not in ALIGN_METHODS:
        raise TrajectoryError(f"unknown alignment {method!r}; choose one of {', '.join(ALIGN_METHODS)}")
    _check_pair(gt, est)
    if method == "none":
        return Alignment(np.eye(4), 1.0, method)
    if method == "origin":
        R = gt.rotations[0] @ est.rotations[0].T  # T_gt0 @ inv(T_est0)
        return Alignment(make_transform(R, gt.positions_m[0] - R @ est.positions_m[0]), 1.0, method)
    if n_to_align == 0 or n_to_align < -1:
        raise TrajectoryError(f"n_to_align must be -1 (all) or positive, got {n_to_align}")
    if n_to_align != -1:
        head = np.arange(min(n_to_align, len(gt)))
        gt, est = gt.select(head), est.select(head)
    if method == "yaw":
        R, t = _align_yaw(gt, est)
        return Alignment(make_transform(R, t), 1.0, method)
    if len(gt) < 3:
        raise TrajectoryError(f"{method} alignment needs at least 3 poses, got {len(gt)}")
    R, t, c = _umeyama(est.positions_m, gt.positions_m, with_scale=(method == "sim3"))
    return Alignment(make_transform(R, t), c, method)


_align = align  # ``evaluate`` takes a parameter of that name


# ----------------------------------------------------------------------------------------------
# Absolute and relative errors


def _angles_deg(R: np.ndarray) -> np.ndarray:
    return np.rad2deg(rotation_angle_rad(R))


def ate(gt: Trajectory, est_aligned: Trajectory) -> ErrorStats:
    """Absolute translational error (m) of associated, aligned poses (evo APE translation_part)."""
    _check_pair(gt, est_aligned)
    return ErrorStats.from_errors(np.linalg.norm(est_aligned.positions_m - gt.positions_m, axis=1))


def ate_rotation(gt: Trajectory, est_aligned: Trajectory) -> ErrorStats:
    """Absolute rotational error (deg): angle of R_est^T R_gt (evo APE rotation_angle_deg)."""
    _check_pair(gt, est_aligned)
    R_err = np.swapaxes(est_aligned.rotations, 1, 2) @ gt.rotations
    return ErrorStats.from_errors(_angles_deg(R_err))


class RpeResult(NamedTuple):
    translation_m: ErrorStats
    rotation_deg: ErrorStats
    pairs: np.ndarray  # (K, 2) indices into the associated trajectories


def _step_lengths(positions: np.ndarray) -> np.ndarray:
    d = np.diff(positions, axis=0)
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def _pairs_by_index(n: int, delta: int, all_pairs: bool) -> np.ndarray:
    """evo ``filters.filter_pairs_by_index``."""
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return np.column_stack([i, i + delta])
    ids = np.arange(0, n, delta)
    return np.column_stack([ids[:-1], ids[1:]])


def _pairs_by_path(positions: np.ndarray, delta: float, tol: float, all_pairs: bool) -> np.ndarray:
    """evo ``filters.filter_pairs_by_path`` (delta and tol in metres of travelled path)."""
    n = positions.shape[0]
    if n < 2:
        return np.zeros((0, 2), dtype=np.intp)
    steps = _step_lengths(positions)
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    if all_pairs:
        # For each i, evo takes the first j > i minimising |(dist[j] - dist[i]) - delta|.
        i = np.arange(n - 1)
        k = np.searchsorted(dist, dist[i] + delta, side="left")
        cand = np.stack([k - 2, k - 1, k, k + 1], axis=1)
        cand = np.clip(cand, (i + 1)[:, None], n - 1)
        cost = np.abs((dist[cand] - dist[i][:, None]) - delta)
        best = cand[i, np.argmin(cost, axis=1)]
        # Among poses at the same path distance (standing still) evo's argmin takes the first.
        best = np.maximum(np.searchsorted(dist, dist[best], side="left"), i + 1)
        ok = np.abs((dist[best] - dist[i]) - delta) <= tol
        return np.column_stack([i[ok], best[ok]])
    # Consecutive pairs: evo restarts a running sum of step lengths at every selected pose; the
    # global cumulative sum finds each next pose, a local sum over that stretch confirms it with
    # evo's exact arithmetic.
    ids = [0]
    start = 0
    while start < n - 1:
        guess = int(np.searchsorted(dist, dist[start] + delta, side="left"))
        stop = min(max(guess + 2, start + 2), n)
        while True:
            local = np.cumsum(steps[start : stop - 1])
            hit = np.flatnonzero(local >= delta)
            if hit.size or stop == n:
                break
            stop = n
        if not hit.size:
            break
        start = start + int(hit[0]) + 1
        ids.append(start)
    ids_arr = np.asarray(ids, dtype=np.intp)
    return np.column_stack([ids_arr[:-1], ids_arr[1:]])


def rpe_pairs(
    est: Trajectory, delta: float = 10, delta_unit: str = "frames", all_pairs: bool = False, rel_tol: float = 0.1
) -> np.ndarray:
    """Index pairs (K, 2) evo's RPE compares, chosen on the estimate's poses."""
    if delta_unit not in DELTA_UNITS:
        raise TrajectoryError(f"unknown delta unit {delta_unit!r}; choose one of {', '.join(DELTA_UNITS)}")
    if not delta > 0:
        raise TrajectoryError(f"delta must be positive, got {delta}")
    if delta_unit == "frames":
        if float(delta) != int(delta):
            raise TrajectoryError(f"delta must be an integer number of frames, got {delta}")
        return _pairs_by_index(len(est), int(delta), all_pairs).astype(np.intp)
    return _pairs_by_path(est.positions_m, float(delta), float(delta) * rel_tol, all_pairs)


def rpe(
    gt: Trajectory,
    est: Trajectory,
    delta: float = 10,
    delta_unit: str = "frames",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
) -> RpeResult:
    """Relative pose error of associated poses, as evo's RPE (translation_part, rotation_angle_deg).

    For each pair (i, j): E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), Q ground truth, P estimate; the
    translation error is |t(E)| in metres, the rotation error the angle of R(E) in degrees.
    ``delta_unit`` "m" selects pairs by travelled path of the estimate (``rel_tol`` is evo's
    relative tolerance, used only with ``all_pairs``). An SE(3) alignment does not change RPE,
    a scale does: pass the Sim(3)-aligned estimate to measure a monocular one in metres.
    """
    _check_pair(gt, est, min_poses=2)
    pairs = rpe_pairs(est, delta, delta_unit, all_pairs, rel_tol)
    if pairs.shape[0] == 0:
        raise TrajectoryError(
            f"delta = {delta} {delta_unit} leaves no pose pair among {len(est)} poses; use a smaller delta"
        )
    i, j = pairs[:, 0], pairs[:, 1]
    Rg, pg, Re, pe = gt.rotations, gt.positions_m, est.rotations, est.positions_m
    Rg_i_T = np.swapaxes(Rg[i], 1, 2)
    Re_i_T = np.swapaxes(Re[i], 1, 2)
    Rq = Rg_i_T @ Rg[j]  # ground-truth relative rotation
    tq = np.einsum("kab,kb->ka", Rg_i_T, pg[j] - pg[i])
    Rp = Re_i_T @ Re[j]
    tp = np.einsum("kab,kb->ka", Re_i_T, pe[j] - pe[i])
    Rq_T = np.swapaxes(Rq, 1, 2)
    t_err = np.einsum("kab,kb->ka", Rq_T, tp - tq)
    R_err = Rq_T @ Rp
    return RpeResult(
        ErrorStats.from_errors(np.linalg.norm(t_err, axis=1)),
        ErrorStats.from_errors(_angles_deg(R_err)),
        pairs,
    )


# ----------------------------------------------------------------------------------------------
# Completion, scale, jumps


class Completion(NamedTuple):
    coverage: float
    time_to_first_valid_s: float | None
    max_gap_s: float | None


def completion(
    gt: Trajectory, est: Trajectory, valid_mask: np.ndarray | None = None, max_gap_s: float | None = None
) -> Completion:
    """Share of the ground truth's time span covered by valid estimates, and when they start.

    Coverage: each valid estimate covers the time from its stamp to the next valid estimate's
    stamp when that gap is at most ``max_gap_s`` (default: 3 x the median period of all
    estimates); the union of these intervals, clipped to [first, last] ground-truth stamp,
    divided by that span. A lone valid estimate covers nothing; a gap longer than ``max_gap_s``
    (tracking lost, relocalised later) is uncovered as a whole. ``time_to_first_valid_s`` is the
    first valid stamp minus the first ground-truth stamp (negative if the estimate starts
    earlier; None without a valid estimate). Raw trajectories, not associated ones.
    """
    if len(gt) < 2:
        raise TrajectoryError("completion needs a ground truth with at least 2 poses")
    g0, g1 = int(gt.stamps_ns[0]), int(gt.stamps_ns[-1])
    stamps = est.stamps_ns
    if valid_mask is not None:
        mask = np.asarray(valid_mask, dtype=bool)
        if mask.shape != (len(est),):
            raise TrajectoryError(f"valid_mask must have shape ({len(est)},), got {mask.shape}")
        stamps = stamps[mask]
    if max_gap_s is None and len(est) >= 2:
        max_gap_s = 3.0 * float(np.median(np.diff(est.stamps_ns))) / NS_PER_S
    first = (int(stamps[0]) - g0) / NS_PER_S if stamps.size else None
    if stamps.size < 2 or max_gap_s is None:
        return Completion(0.0, first, max_gap_s)
    starts, ends = stamps[:-1], stamps[1:]
    linked = (ends - starts) <= int(round(max_gap_s * NS_PER_S))
    covered = np.clip(ends[linked], g0, g1) - np.clip(starts[linked], g0, g1)
    return Completion(float(np.sum(covered)) / (g1 - g0), first, max_gap_s)


class ScaleError(NamedTuple):
    scale: float  # Sim(3) scale mapping the estimate onto the ground truth (evo's scale correction)
    error: float  # |1 - scale|


def scale_error(gt: Trajectory, est: Trajectory) -> ScaleError:
    """Scale of a Sim(3) fit of associated poses; an estimate 0.8x too small gives scale 1.25."""
    s = align(gt, est, "sim3").scale
    return ScaleError(s, abs(1.0 - s))


class Jump(NamedTuple):
    translation_m: float
    translation_stamp_ns: int
    rotation_deg: float
    rotation_stamp_ns: int


def largest_jump(gt: Trajectory, est_aligned: Trajectory) -> Jump:
    """Largest step error between consecutive associated poses: the pose jump a user sees.

    Translation: max ||(p_est[i+1] - p_est[i]) - (p_gt[i+1] - p_gt[i])|| in the aligned frame;
    rotation: max angle of (R_gt[i]^T R_gt[i+1])^T (R_est[i]^T R_est[i+1]), in degrees. Stamps
    are the estimate's stamp of pose i+1, where the jump lands.
    """
    _check_pair(gt, est_aligned, min_poses=2)
    step_err = np.diff(est_aligned.positions_m, axis=0) - np.diff(gt.positions_m, axis=0)
    t = np.linalg.norm(step_err, axis=1)
    Rg, Re = gt.rotations, est_aligned.rotations
    dRg = np.swapaxes(Rg[:-1], 1, 2) @ Rg[1:]
    dRe = np.swapaxes(Re[:-1], 1, 2) @ Re[1:]
    r = _angles_deg(np.swapaxes(dRg, 1, 2) @ dRe)
    kt, kr = int(np.argmax(t)), int(np.argmax(r))
    stamps = est_aligned.stamps_ns
    return Jump(float(t[kt]), int(stamps[kt + 1]), float(r[kr]), int(stamps[kr + 1]))


# ----------------------------------------------------------------------------------------------
# One report


def evaluate(
    gt: Trajectory,
    est: Trajectory,
    align: str = "se3",
    delta: float = 10,
    delta_unit: str = "frames",
    max_diff_s: float = 0.01,
    *,
    offset_s: float = 0.0,
    n_to_align: int = -1,
    max_gap_s: float | None = None,
) -> dict[str, Any]:
    """Every metric of one estimate against ground truth, as a JSON-ready dict.

    RPE is computed on the aligned estimate (so a Sim(3) alignment puts it in metres) and is
    None, with a warning, when the trajectory is too short for ``delta``. Completion uses the
    raw trajectories; the other metrics the associated poses.
    """
    method = align
    gt_m, est_m = associate(gt, est, max_diff_s=max_diff_s, offset_s=offset_s)
    alignment = _align(gt_m, est_m, method, n_to_align)
    est_a = alignment.apply(est_m)
    t_err, r_err = ate(gt_m, est_a), ate_rotation(gt_m, est_a)
    try:
        rpe_result: RpeResult | None = rpe(gt_m, est_a, delta, delta_unit)
    except TrajectoryError as exc:
        log.warning("RPE not computed: %s", exc)
        rpe_result = None
    comp = completion(gt, est, max_gap_s=max_gap_s)
    if len(gt_m) >= 3:
        try:
            if method == "sim3":
                scale = ScaleError(alignment.scale, abs(1.0 - alignment.scale))
            else:
                scale = scale_error(gt_m, est_m)
        except TrajectoryError as exc:
            log.warning("scale not computed: %s", exc)
            scale = None
    else:
        scale = None
    jump = largest_jump(gt_m, est_a) if len(gt_m) >= 2 else None
    return {
        "association": {
            "gt_poses": len(gt),
            "est_poses": len(est),
            "matched": len(gt_m),
            "matched_share_of_est": len(gt_m) / len(est),
            "max_diff_s": float(max_diff_s),
            "offset_s": float(offset_s),
        },
        "alignment": {**alignment.to_dict(), "n_to_align": int(n_to_align)},
        "ate": {"translation_m": t_err.to_dict(), "rotation_deg": r_err.to_dict()},
        "rpe": None
        if rpe_result is None
        else {
            "delta": float(delta),
            "delta_unit": delta_unit,
            "pairs": int(rpe_result.pairs.shape[0]),
            "translation_m": rpe_result.translation_m.to_dict(),
            "rotation_deg": rpe_result.rotation_deg.to_dict(),
        },
        "completion": {
            "coverage": comp.coverage,
            "time_to_first_pose_s": comp.time_to_first_valid_s,
            "max_gap_s": comp.max_gap_s,
        },
        "scale_error": None if scale is None else {"scale": float(scale.scale), "error": float(scale.error)},
        "largest_jump": None if jump is None else jump._asdict(),
    }
