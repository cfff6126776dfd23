"""Scoring a multi-device run against the scene's ground truth: alignment, anchors, global trajectories, merges.

Pure (numpy): what ``arcoord bench coordination`` recorded goes in, figures come out. Times are on the scene's
shared clock (seconds from its first frame); every device's ground truth lies in the scene's world frame. The
space's global frame is arbitrary, so one rigid transform ``T_world_global`` for the whole scene (fitted to every
device's global poses at once, never per device) maps it onto the world.

* ``alignment error``: each valid ``Alignment`` of a device's map placed at the keyframe it is the correction at,
  ``T_world_global T_global_local T_local_cam(keyframe)``, against that keyframe's true camera;
* ``anchor error``: where a device shows an anchor, in the world: ``T_world_cam(j) T_global_cam(j)^-1
  T_global_anchor`` at each of its frames ``j`` (its true camera, the pose it was given, the anchor as it last had
  it), against where the host put it (its true camera at the hosting frame, times ``T_cam_anchor``);
* ``ATE``: each device's global camera positions after ``T_world_global``, over its ``global_valid`` frames;
* ``jump``: how far an alignment change moved the shown global pose in one frame, beyond what the device's own
  local motion explains;
* ``false merge``: an accepted cross-device constraint more than 10 cm or 5 degrees off the truth;
* ``shared view share``: how much of what a device sees another has seen from nearly where it stands (cameras
  within 1 m and 30 degrees, from the ground truth): place recognition by appearance needs such views, and two
  devices that see the same surfaces only from far apart may never be merged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from arcoord.common.geometry import invert_transform, make_transform, rotation_fitting

SHARED_VIEW_M = 1.0
SHARED_VIEW_DEG = 30.0
FALSE_MERGE_M = 0.10
FALSE_MERGE_DEG = 5.0
TARGETS = {
    "time_to_alignment_s": 2.0, "alignment_error_m": 0.03, "alignment_error_deg": 1.0, "anchor_error_m": 0.03,
    "ate_m": 0.05, "valid_share": 0.90, "false_merges": 0, "jump_m": 0.01,
}  # fmt: skip


@dataclass
class DeviceRecord:
    """What one device did in a run (poses as 4x4, None where absent)."""

    name: str
    frame_times_s: np.ndarray  # (N,) scene clock, the frames sent
    T_world_cam: np.ndarray  # (N, 4, 4) truth
    T_local_cam: list  # per frame: the pose it got back (4x4) or None
    T_global_cam: list  # per frame: its global pose or None (not global_valid)
    first_overlap_s: float | None = None  # with any other device (None: never, or no record)
    alignments: list = field(default_factory=list)  # (T_global_local, T_local_cam of its keyframe, frame index)
    epochs: int = 0


@dataclass
class AnchorRecord:
    anchor_id: str
    host: str
    T_world_anchor: np.ndarray  # where the host put it, in the world (truth)
    seen: dict = field(default_factory=dict)  # device -> [(frame index from which it held, T_global_anchor)]


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(m, deg) between two poses."""
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), _angle_deg(T_est[:3, :3].T @ T_true[:3, :3])


def fit_world_global(devices: list[DeviceRecord]) -> np.ndarray | None:
    """The one rigid T_world_global that puts every device's global camera positions onto the truth (Umeyama,
    no scale); None with fewer than three global poses."""
    est, true = [], []
    for d in devices:
        for T, Tw in zip(d.T_global_cam, d.T_world_cam):
            if T is not None:
                est.append(T[:3, 3])
                true.append(Tw[:3, 3])
    if len(est) < 3:
        return None
    x, y = np.array(est), np.array(true)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    R, _ = rotation_fitting((y - my).T @ (x - mx) / len(x))
    return make_transform(R, my - R @ mx)


def _summary(values) -> dict:
    v = np.asarray(values, float)
    if not v.size:
        return {"n": 0}
    return {"n": int(v.size), "p50": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max()),
            "first": float(v[0])}  # fmt: skip


def score_device(d: DeviceRecord, T_world_global: np.ndarray) -> dict:
    valid = np.array([T is not None for T in d.T_global_cam], bool)
    first_valid = int(np.argmax(valid)) if valid.any() else None
    out: dict = {"frames": len(d.frame_times_s), "global_valid_frames": int(valid.sum()), "epochs": d.epochs,
                 "first_overlap_s": d.first_overlap_s}  # fmt: skip
    out["first_aligned_s"] = None if first_valid is None else float(d.frame_times_s[first_valid])
    if out["first_aligned_s"] is not None:
        start = d.first_overlap_s if d.first_overlap_s is not None else float(d.frame_times_s[0])
        out["time_to_alignment_s"] = max(0.0, out["first_aligned_s"] - start)
    else:
        out["time_to_alignment_s"] = None
    # alignment errors at the keyframe each alignment is the correction at
    a_m, a_deg = [], []
    for T_global_local, T_local_cam, index in d.alignments:
        m, deg = error(T_world_global @ T_global_local @ T_local_cam, d.T_world_cam[index])
        a_m.append(m)
        a_deg.append(deg)
    out["alignment_error_m"], out["alignment_error_deg"] = _summary(a_m), _summary(a_deg)
    # the global trajectory in the world
    if valid.any():
        positions = np.array([(T_world_global @ T)[:3, 3] for T in np.array(d.T_global_cam, dtype=object)[valid]])
        residual = np.linalg.norm(positions - d.T_world_cam[valid, :3, 3], axis=1)
        out["ate_m"] = float(np.sqrt(np.mean(residual**2)))
        out["ate_max_m"] = float(residual.max())
    else:
        out["ate_m"] = out["ate_max_m"] = None
    from_s = (d.first_overlap_s if d.first_overlap_s is not None else float(d.frame_times_s[0])) + 2.0
    after = d.frame_times_s >= from_s
    posed = np.array([T is not None for T in d.T_local_cam], bool)
    out["valid_share_from_overlap_2s"] = float(valid[after].mean()) if after.any() else None
    # of the frames that got a pose back at all (in real time an overloaded engine drops frames: no pose)
    out["valid_share_of_posed_from_overlap_2s"] = float(valid[after & posed].mean()) if (after & posed).any() else None
    # jumps of the shown global pose from alignment changes
    jumps = []
    for j in range(1, len(valid)):
        if valid[j] and valid[j - 1] and d.T_local_cam[j] is not None and d.T_local_cam[j - 1] is not None:
            T_global_out = d.T_global_cam[j - 1] @ invert_transform(d.T_local_cam[j - 1])
            jumps.append(float(np.linalg.norm(d.T_global_cam[j][:3, 3] - (T_global_out @ d.T_local_cam[j])[:3, 3])))
    out["jump_m"] = _summary(jumps) if jumps else {"n": 0}
    # frames posed but not placed after the first alignment (a new epoch that did not keep its placement, say)
    out["global_lost_frames"] = int((posed & ~valid)[first_valid:].sum()) if first_valid is not None else None
    return out


def shared_view_share(d: DeviceRecord, others: list[DeviceRecord]) -> float | None:
    """The share of ``d``'s frames from its first overlap at which a camera of ``others``, at any time of their
    runs, stood within ``SHARED_VIEW_M`` of its own and looked within ``SHARED_VIEW_DEG`` of its way (None: no
    frames or no others)."""
    start = d.first_overlap_s if d.first_overlap_s is not None else float(d.frame_times_s[0])
    mine = d.T_world_cam[d.frame_times_s >= start]
    if not len(mine) or not others:
        return None
    theirs = np.concatenate([o.T_world_cam for o in others])
    cos_max = np.cos(np.radians(SHARED_VIEW_DEG))
    shared = np.zeros(len(mine), bool)
    for s in range(0, len(mine), 256):  # blocks bound the pairwise arrays' memory
        block = mine[s : s + 256]
        near = np.linalg.norm(block[:, None, :3, 3] - theirs[None, :, :3, 3], axis=2) <= SHARED_VIEW_M
        alike = block[:, :3, 2] @ theirs[:, :3, 2].T >= cos_max  # optical axes (the cameras' z)
        shared[s : s + 256] = (near & alike).any(axis=1)
    return float(shared.mean())


def score_anchor(a: AnchorRecord, devices: dict[str, DeviceRecord]) -> dict:
    """Per device that held it: the world error of where it showed the anchor, over its global-valid frames."""
    out = {}
    for name, versions in a.seen.items():
        d = devices[name]
        versions = sorted(versions, key=lambda v: v[0])
        m, deg = [], []
        for j, T in enumerate(d.T_global_cam):
            held = [v for v in versions if v[0] <= j]
            if T is None or not held:
                continue
            shown = d.T_world_cam[j] @ invert_transform(T) @ held[-1][1]
            e = error(shown, a.T_world_anchor)
            m.append(e[0])
            deg.append(e[1])
        out[name] = {"error_m": _summary(m), "error_deg": _summary(deg), "host": name == a.host}
    return out


def false_merges(constraints: list[dict], devices: dict[str, DeviceRecord], frame_index) -> dict:
    """Cross-device constraints (``kind`` match, ``T_a_b`` camera to camera) against the truth; ``frame_index(device,
    frame_seq)`` gives the frame's index in that device's record (None when outside it)."""
    checked, false, errors = 0, [], []
    for c in constraints:
        if c["device_a"] == c["device_b"] or c["device_a"] not in devices or c["device_b"] not in devices:
            continue
        ia, ib = frame_index(c["device_a"], c["frame_seq_a"]), frame_index(c["device_b"], c["frame_seq_b"])
        if ia is None or ib is None:
            continue
        true = invert_transform(devices[c["device_a"]].T_world_cam[ia]) @ devices[c["device_b"]].T_world_cam[ib]
        m, deg = error(c["T_a_b"], true)
        checked += 1
        errors.append(m)
        if m > FALSE_MERGE_M or deg > FALSE_MERGE_DEG:
            false.append({**{k: v for k, v in c.items() if k != "T_a_b"}, "error_m": m, "error_deg": deg})
    return {"checked": checked, "false": len(false), "false_constraints": false[:20], "error_m": _summary(errors)}


def targets(report: dict, overlapping: bool) -> dict:
    """Which of the issue's targets the scored run meets (no-overlap scenes: only that nothing merged falsely)."""
    out = {"no_false_merges": report["constraints"]["false"] == 0}
    if not overlapping:
        out["nothing_aligned_but_the_first"] = sum(
            1 for d in report["devices"].values() if d["first_aligned_s"] is not None
        ) <= 1
        return out
    devices = [d for d in report["devices"].values() if d["first_overlap_s"] is not None]
    t = [d["time_to_alignment_s"] for d in devices]
    out["aligned_within_2s_of_overlap"] = bool(devices) and all(x is not None and x <= TARGETS["time_to_alignment_s"]
                                                                 for x in t)  # fmt: skip
    out["alignment_error_under_3cm_1deg"] = all(
        d["alignment_error_m"].get("p90", np.inf) < TARGETS["alignment_error_m"]
        and d["alignment_error_deg"].get("p90", np.inf) < TARGETS["alignment_error_deg"]
        for d in report["devices"].values() if d["alignment_error_m"].get("n")
    )  # fmt: skip
    out["ate_under_5cm"] = all(d["ate_m"] is not None and d["ate_m"] < TARGETS["ate_m"]
                               for d in report["devices"].values())  # fmt: skip
    out["valid_90pct_from_overlap_2s"] = all(
        d["valid_share_from_overlap_2s"] is not None and d["valid_share_from_overlap_2s"] >= TARGETS["valid_share"]
        for d in devices
    )  # fmt: skip
    # the selector moves the shown pose by at most 1 cm a frame: a jump of exactly that is the bound held
    out["jumps_under_1cm"] = all(d["jump_m"].get("max", 0.0) <= TARGETS["jump_m"] + 1e-4
                                 for d in report["devices"].values())  # fmt: skip
    cross = [v["error_m"].get("p90", np.inf) for a in report["anchors"].values() for k, v in a.items() if not v["host"]]
    out["anchors_under_3cm"] = bool(cross) and all(x < TARGETS["anchor_error_m"] for x in cross)
    return out
