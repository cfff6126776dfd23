"""Measure the live ORB-SLAM3 engine on rendered EuRoC sequences, one fresh process per run.

Usage: ``python -m arcoord.engines.orbslam3.tests.measure_live SEQ_ROOT... --mode mono|mono_inertial
[--features N] [--levels L] [--metric-after S] [--vocabulary PATH] [--json OUT]``. Frames are fed at
camera rate (ORB-SLAM3's mapping threads run beside tracking, as live), each with the IMU samples
since the previous frame (frame 0: one frame period of them). Prints one JSON line per run.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def feed(engine, seq, pace: float | None = 1.0, max_frames: int | None = None) -> dict:
    """Every frame of ``seq`` through ``engine``; per-frame outputs and wall times as arrays."""
    from arcoord.engines.base import EngineInput

    stamps = seq.frame_stamps_ns
    n = len(seq) if max_frames is None else min(len(seq), max_frames)
    shift_ns = int(round(seq.imu_calibration.timeshift_cam_imu_s * 1e9))
    period_ns = int(round(1e9 / seq.camera.rate_hz))
    slam_s, raw_T = [], []  # ORB-SLAM3's time and its own T_orb_body of each frame
    T_cam_body = np.linalg.inv(seq.camera.T_body_cam)
    track_monocular = engine._slam.track_monocular

    def timed(*args, **kwargs):  # ORB-SLAM3's own share of each frame
        tick = time.perf_counter()
        result = track_monocular(*args, **kwargs)
        slam_s.append(time.perf_counter() - tick)
        ok = result.pose_valid and result.pose_wc is not None
        raw_T.append(np.asarray(result.pose_wc) @ T_cam_body if ok else np.full((4, 4), np.nan))
        return result

    engine._slam.track_monocular = timed
    binding_s = {}

    def timed_call(name, method):
        def call(*args, **kwargs):
            tick = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                binding_s[name] = binding_s.get(name, 0.0) + time.perf_counter() - tick

        return call

    for name in ("tracked_map_points", "tracked_keypoints", "map_changed", "time_from_imu_init"):
        setattr(engine._slam, name, timed_call(name, getattr(engine._slam, name)))
    out = {k: [] for k in ("stamp_ns", "valid", "metric", "epoch", "state", "track_s", "T", "keyframe", "tracked",
                           "inliers", "residual_px", "kf_landmarks", "kf_keypoints")}  # fmt: skip
    for i in range(n):
        t = int(stamps[i])
        t_prev = int(stamps[i - 1]) if i else t - period_ns
        inp = EngineInput(t, seq.image(i), seq.imu_between(t_prev + shift_ns, t + shift_ns), frame_seq=i)
        tick = time.perf_counter()
        o = engine.track(inp)
        dt = time.perf_counter() - tick
        out["stamp_ns"].append(t)
        out["valid"].append(o.pose_valid)
        out["metric"].append(o.metric)
        out["epoch"].append(o.map_epoch)
        out["state"].append(o.state)
        out["track_s"].append(dt)
        out["T"].append(o.T_local_body if o.pose_valid else np.full((4, 4), np.nan))
        out["keyframe"].append(o.keyframe is not None)
        out["tracked"].append(o.health.tracked_features)
        out["inliers"].append(o.health.inliers)
        out["residual_px"].append(o.health.residual_px)
        if o.keyframe is not None:
            out["kf_landmarks"].append(int((o.keyframe.landmark_ids >= 0).sum()))
            out["kf_keypoints"].append(len(o.keyframe.keypoints_px))
        if pace and i + 1 < n:
            wait_s = (int(stamps[i + 1]) - t) * 1e-9 / pace - dt
            if wait_s > 0:
                time.sleep(wait_s)
    out["slam_s"] = slam_s
    out["raw_T"] = raw_T
    log.warning("binding calls, ms per frame: %s", {k: round(1e3 * v / n, 3) for k, v in binding_s.items()})
    return {k: np.asarray(v) for k, v in out.items()}


def trajectory(stamps_ns, T):
    from arcoord.common.geometry import quat_wxyz_from_rotation
    from arcoord.common.trajectory import Trajectory

    return Trajectory(np.asarray(stamps_ns, np.int64), T[:, :3, 3], quat_wxyz_from_rotation(T[:, :3, :3]))


def report(seq, run: dict, mode: str) -> dict:
    """The figures of one run against the body ground truth."""
    from arcoord.common.metrics import align, associate, ate, largest_jump

    shift_ns = int(round(seq.imu_calibration.timeshift_cam_imu_s * 1e9))
    gt = seq.groundtruth.trajectory
    t0 = int(run["stamp_ns"][0])
    valid = run["valid"].astype(bool)
    ms = 1e3 * run["track_s"]
    slam_ms = 1e3 * run["slam_s"]
    r = {"frames": int(len(valid)), "ms_p50": float(np.median(ms)), "ms_p95": float(np.percentile(ms, 95)),
         "orbslam3_ms_p50": float(np.median(slam_ms)), "orbslam3_ms_p95": float(np.percentile(slam_ms, 95)),
         "wrapper_ms_p50": float(np.median(ms - slam_ms)), "wrapper_ms_p95": float(np.percentile(ms - slam_ms, 95)),
         "epochs": int(len(set(run["epoch"][valid].tolist()))) if valid.any() else 0}  # fmt: skip
    if not valid.any():
        return r
    first = int(np.argmax(valid))
    r["ms_p50_after_init"] = float(np.median(ms[first:]))
    r["ms_p95_after_init"] = float(np.percentile(ms[first:], 95))
    r["first_pose_s"] = (int(run["stamp_ns"][first]) - t0) * 1e-9
    r["completion_after_init"] = float(valid[first:].mean())
    r["states"] = {s: int((run["state"] == s).sum()) for s in set(run["state"].tolist())}
    r["keyframes"] = int(run["keyframe"].sum())
    if len(run["kf_landmarks"]):
        r["kf_landmarks_mean"] = float(np.mean(run["kf_landmarks"]))
        r["kf_keypoints_mean"] = float(np.mean(run["kf_keypoints"]))
    r["inliers_over_tracked"] = float(np.sum(run["inliers"][valid]) / max(1, np.sum(run["tracked"][valid])))
    r["residual_px_mean"] = float(np.mean(run["residual_px"][valid]))

    def evaluate(mask, method):
        est = trajectory(run["stamp_ns"][mask] + shift_ns, run["T"][mask])
        g, e = associate(gt, est, max_diff_s=0.005)
        a = align(g, e, method)
        ea = a.apply(e)
        j = largest_jump(g, ea)
        return {"n": len(e), "ate_rmse_m": float(ate(g, ea).rmse), "scale": float(a.scale),
                "jump_m": j.translation_m, "jump_deg": j.rotation_deg,
                "jump_at_s": (j.translation_stamp_ns - shift_ns - t0) * 1e-9}  # fmt: skip

    def evaluate_raw(mask, method):  # bare ORB-SLAM3 live poses on the same frames
        ok = mask & np.isfinite(run["raw_T"][:, 0, 0])
        est = trajectory(run["stamp_ns"][ok] + shift_ns, run["raw_T"][ok])
        g, e = associate(gt, est, max_diff_s=0.005)
        a = align(g, e, method)
        j = largest_jump(g, a.apply(e))
        return {"ate_rmse_m": float(ate(g, a.apply(e)).rmse), "scale": float(a.scale), "jump_m": j.translation_m}

    r["sim3_all_valid"] = evaluate(valid, "sim3")
    r["raw_sim3_all_valid"] = evaluate_raw(valid, "sim3")
    metric = run["metric"].astype(bool) & valid
    if metric.any():
        m0 = int(np.argmax(metric))
        r["first_metric_s"] = (int(run["stamp_ns"][m0]) - t0) * 1e-9
        r["completion_after_metric"] = float(metric[m0:].mean())
        r["se3_metric"] = evaluate(metric, "se3")
        r["sim3_metric"] = evaluate(metric, "sim3")
        r["raw_se3_metric"] = evaluate_raw(metric, "se3")
        r["epochs_metric"] = int(len(set(run["epoch"][metric].tolist())))
    return r


def run_one(root: str, mode: str, vocabulary: str, features: int | None, levels: int | None,
            metric_after_s: float, max_frames: int | None) -> dict:  # fmt: skip
    """One engine over one sequence, in this process (call it in a fresh one)."""
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.engines.orbslam3.engine import MONO_INERTIAL_ORB, MONO_ORB, OrbSlam3Engine
    from arcoord.engines.orbslam3.settings import OrbExtractorSettings

    seq = read_euroc(root)
    inertial = mode == "mono_inertial"
    base = MONO_INERTIAL_ORB if inertial else MONO_ORB
    orb = OrbExtractorSettings(n_features=features or base.n_features, n_levels=levels or base.n_levels,
                               scale_factor=base.scale_factor)  # fmt: skip
    tick = time.perf_counter()
    engine = OrbSlam3Engine(mode, DeviceCalibration.of_sequence(seq), vocabulary, inertial=inertial, orb=orb,
                            metric_after_s=metric_after_s)  # fmt: skip
    construct_s = time.perf_counter() - tick
    try:
        run = feed(engine, seq, max_frames=max_frames)
    finally:
        engine.close()
    r = {"sequence": Path(root).name, "mode": mode, "features": orb.n_features, "levels": orb.n_levels,
         "metric_after_s": metric_after_s, "construct_s": construct_s}  # fmt: skip
    kf = np.asarray(engine.keyframe_extract_s) * 1e3
    if kf.size:
        r["keyframe_ms_p50"], r["keyframe_ms_max"] = float(np.median(kf)), float(kf.max())
    r.update(report(seq, run, mode))
    return r


def _child(queue, *args):
    import os

    fd = os.open("/dev/null", os.O_WRONLY)  # ORB-SLAM3's console output
    os.dup2(fd, 1)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("arcoord.engines.orbslam3.engine").setLevel(logging.INFO)
    try:
        queue.put(run_one(*args))
    except BaseException as exc:
        queue.put({"error": f"{type(exc).__name__}: {exc}"})


def _outputs_in_child(queue, root: str, vocabulary: str, inertial: bool, max_frames: int | None) -> None:
    import os

    fd = os.open(os.devnull, os.O_WRONLY)  # ORB-SLAM3's console output
    os.dup2(fd, 1)
    try:
        from arcoord.common.calibration import DeviceCalibration
        from arcoord.common.datasets.euroc import read_euroc
        from arcoord.engines.orbslam3.engine import OrbSlam3Engine

        seq = read_euroc(root)
        engine = OrbSlam3Engine("test", DeviceCalibration.of_sequence(seq), vocabulary, inertial=inertial)
        try:
            run = feed(engine, seq, pace=1.0, max_frames=max_frames)
        finally:
            engine.close()
        queue.put({k: run[k] for k in ("stamp_ns", "valid", "metric", "epoch", "state", "T", "track_s")})
    except BaseException as exc:
        queue.put({"error": f"{type(exc).__name__}: {exc}"})


def run_isolated(root, vocabulary, inertial: bool, max_frames: int | None = None, timeout_s: float = 600) -> dict:
    """``feed``'s per-frame outputs of a default engine over a sequence, run in a spawned process."""
    import queue as queue_module

    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    process = context.Process(target=_outputs_in_child, args=(queue, str(root), str(vocabulary), inertial, max_frames))
    process.start()
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            try:
                result = queue.get(timeout=1.0)
                break
            except queue_module.Empty:
                if not process.is_alive() or time.monotonic() > deadline:
                    raise RuntimeError(f"ORB-SLAM3 child ended without a result (exit code {process.exitcode})")
    finally:
        process.join(timeout=60)
    if "error" in result:
        raise RuntimeError(result["error"])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("roots", nargs="+")
    parser.add_argument("--mode", default="mono", choices=("mono", "mono_inertial"))
    parser.add_argument("--vocabulary", default="data/orb_vocabulary.txt")
    parser.add_argument("--features", type=int)
    parser.add_argument("--levels", type=int)
    parser.add_argument("--metric-after", type=float, default=0.5)
    parser.add_argument("--max-frames", type=int)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    context = multiprocessing.get_context("spawn")
    for root in args.roots:
        queue = context.Queue()
        p = context.Process(target=_child, args=(queue, root, args.mode, args.vocabulary, args.features,
                                                 args.levels, args.metric_after, args.max_frames))  # fmt: skip
        p.start()
        result = queue.get()
        p.join()
        line = json.dumps(result)
        log.warning("%s", line)
        if args.json:
            with args.json.open("a") as f:
                f.write(line + "\n")


if __name__ == "__main__":
    main()
