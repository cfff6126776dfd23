"""The device's pose in its space's frame: the global map's alignments of the engines' maps, carried onto the output.

Pure numpy, no bus, no threads (``SelectorModule`` calls it under its lock). The global map places each engine map
(engine, epoch) in the space: ``T_global_local``, the correction at the map's newest keyframe, which follows the
map's drift a few times a second. The output (the selector's pose) lives in a frame of its own ("out"), so its
placement ``T_global_out`` is estimated per frame from the engines that are placed:

* Per engine e, its newest pose at a frame j (at or before the output's frame k, within ``max_lag_frames``) that
  the output also stood at, in e's current epoch, metric: ``T_global_out(e) = T_global_local(e) T_local_body(e, j)
  T_out_body(j)^-1``. Pairing at j, not k, keeps a lagging engine from being off by its lag's motion.
* Those are fused as the body poses ``T_global_out(e) T_out_body(k)`` they give: position by the weighted mean
  (weights 1 / sigma_m^2), rotation by the weighted mean on the tangent space of the first (1 / sigma_deg^2).
* An epoch with no alignment of its own but an epoch link to a placed previous epoch inherits ``T_global_local(prev)
  T_previous_current`` at once (its sigmas grown by the link's, root-sum-square); links chain. An epoch's own
  alignment, valid or not, overrides what it would inherit: the global map knows the links too, so its word wins.
* The first target (and the first after a loss of placement) is taken as it is; afterwards the displayed pose
  ``T_global_out T_out_body T_body_display`` (the camera, with the selector's ``T_body_cam``) moves toward the
  target's by at most ``max_step_m`` and turns by at most ``max_step_deg`` a frame (rotated about the camera, so a
  turn moves what is displayed by nothing), so an alignment change never makes the device's global pose jump.
* A change of the output's frame (forwarding: a switch of engine or a new epoch) keeps the displayed pose's offset
  from the target, ``T_global_out T_global_target^-1`` (no output frame enters it), so that does not jump either.

Expected error: the sigma of the target plus the distance still to go. The engines of one device are placed
against the same map, often through each other (``via`` "engine_tie"), so their errors are not independent: the
fused sigma is the weighted mean of theirs (not sqrt(1 / sum w), which would claim an accuracy no alignment has),
grown by the weighted spread of the engines' positions about the fused one (engines that disagree).

Staleness: an alignment not refreshed for ``stale_after_s`` still counts. The global map refreshes at 1 Hz or more
and says ``valid = False`` when a map is no longer placed; a map that went quiet (restarting, overloaded) must not
blank every device of its space, and the old correction is still the best there is. Its sigma grows by
``stale_growth_m_per_s`` past the timeout (the engine drifts away from the correction), so a fresh alignment of
another engine outweighs it and the error figure says so.

Version: a counter (0: never placed) that changes whenever what the placement rests on does: the engines counted,
their epochs, the alignment versions and links they rest on, the output's frame, or a loss of placement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arcoord.common.geometry import make_transform, so3_log
from arcoord.selector.select import EngineEstimate

_VERSION_MOD = 2**32  # SelectedPose.alignment_version is a uint32; 0 stays "never placed"


@dataclass(frozen=True)
class GlobalPoseSettings:
    max_step_m: float = 0.01  # the displayed global pose moves at most this far a frame toward a new target
    max_step_deg: float = 0.2  # and turns at most this much
    stale_after_s: float = 10.0  # an alignment not refreshed for this long still counts, its sigma growing
    stale_growth_m_per_s: float = 0.01  # its sigma_m, by this much a second past stale_after_s (drift, roughly)
    sigma_floor_m: float = 0.001  # weights 1 / (sigma^2 + floor^2): a sigma of 0 (unknown) weighs as this
    sigma_floor_deg: float = 0.01
    max_lag_frames: int = 15  # an engine whose newest pose paired with the output is older does not count
    history_frames: int = 64  # frames of engine and output poses kept for pairing
    reorder_s: float = 2.0  # a lower alignment version than the one held, within this of it, is a late reply
    max_link_depth: int = 64  # epoch links followed back at most (a cycle ends there)


@dataclass(frozen=True, eq=False)
class Placement:
    """Where an engine epoch's local frame sits in the space, and what that rests on."""

    T_global_local: np.ndarray
    sigma_m: float
    sigma_deg: float
    basis: tuple  # (epoch, version) of the alignment, then (epoch, revision) of each link followed


@dataclass(frozen=True, eq=False)
class GlobalOutput:
    """What the SelectedPose of one frame says of the space's frame."""

    valid: bool
    T_global_out: np.ndarray | None  # the output's frame in the space's (None when not valid)
    version: int
    error_m: float  # expected position error (1 sigma, m), 0 when not valid
    engines: tuple[str, ...] = ()  # the engines the target came from


@dataclass(frozen=True, eq=False)
class _Alignment:
    T_global_local: np.ndarray
    valid: bool
    version: int
    sigma_m: float
    sigma_deg: float
    received_ns: int


@dataclass(frozen=True, eq=False)
class _Link:
    previous_epoch: int
    T_previous_current: np.ndarray
    sigma_m: float
    sigma_deg: float
    revision: int


def _inverse(T: np.ndarray) -> np.ndarray:
    """The inverse of one rigid 4x4 transform (``invert_transform`` without its stacking: a third the time)."""
    out = np.empty((4, 4))
    R_t = T[:3, :3].T
    out[:3, :3] = R_t
    out[:3, 3] = -(R_t @ T[:3, 3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _exp(omega_rad: np.ndarray) -> np.ndarray:
    """Rodrigues' formula (scipy's Rotation costs 20-110 us a call, and this runs a few times a frame)."""
    theta = float(np.sqrt(omega_rad @ omega_rad))
    if theta < 1e-12:
        return np.eye(3) + _skew(omega_rad)
    K = _skew(omega_rad / theta)
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def _log(R: np.ndarray) -> np.ndarray:
    cos = min(max((R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0, -1.0), 1.0)
    theta = float(np.arccos(cos))
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return vee / 2.0
    if theta > np.pi - 1e-3:  # sin(theta) vanishes: the general formula is ill-conditioned
        return so3_log(R)
    return vee * (theta / (2.0 * np.sin(theta)))


class GlobalPose:
    """Per output frame: the output's placement in the space, fused from the placed engines and slewed.

    Feed it every alignment (``observe_alignment``), every epoch link (``observe_link``) and every engine pose
    (``observe_estimate``) as they come; ``update`` once per output frame says what to publish.
    """

    def __init__(self, settings: GlobalPoseSettings = GlobalPoseSettings(), T_body_display: np.ndarray | None = None):
        self.settings = settings
        self._T_body_display = np.eye(4) if T_body_display is None else np.asarray(T_body_display, float)
        self.version = 0
        self.T_global_out: np.ndarray | None = None
        self._alignments: dict[tuple[str, int], _Alignment] = {}
        self._links: dict[tuple[str, int], _Link] = {}
        self._estimates: dict[str, dict[int, EngineEstimate]] = {}  # per engine, by frame
        self._current: dict[str, tuple[int, int]] = {}  # per engine: (frame, epoch) of its newest pose
        self._out: dict[int, np.ndarray] = {}  # T_out_body by frame, in the output frame ``_out_frame``
        self._out_frame: str | None = None
        self._T_global_target: np.ndarray | None = None  # the last target, in ``_out_frame``
        self._basis: tuple | None = None  # what the last target rested on (None: not placed)

    def observe_alignment(
        self,
        engine: str,
        epoch: int,
        T_global_local: np.ndarray,
        valid: bool,
        version: int,
        sigma_m: float,
        sigma_deg: float,
        received_ns: int,
    ) -> bool:
        """Hold the newest alignment of (engine, epoch); False if it is older than the one held (a late reply).

        A lower version arriving ``reorder_s`` or more after the one held is taken: the global map restarted.
        """
        key = (str(engine), int(epoch))
        held = self._alignments.get(key)
        soon_after = held is not None and received_ns - held.received_ns < self.settings.reorder_s * 1e9
        if soon_after and version < held.version:
            return False
        self._alignments[key] = _Alignment(np.asarray(T_global_local, float), bool(valid), int(version),
                                           float(sigma_m), float(sigma_deg), int(received_ns))  # fmt: skip
        return True

    def observe_link(
        self,
        engine: str,
        epoch: int,
        previous_epoch: int,
        T_previous_current: np.ndarray,
        sigma_m: float,
        sigma_deg: float,
    ) -> bool:
        """Hold how (engine, epoch) relates to its previous epoch (every pose of the epoch repeats it); False if
        it names the epoch itself."""
        if int(previous_epoch) == int(epoch):
            return False
        key = (str(engine), int(epoch))
        T = np.asarray(T_previous_current, float)
        held = self._links.get(key)
        same = held is not None and (held.previous_epoch, held.sigma_m, held.sigma_deg) == (
            int(previous_epoch), float(sigma_m), float(sigma_deg))  # fmt: skip
        if same and np.array_equal(held.T_previous_current, T):  # the same link repeated: nothing changed
            return True
        revision = 0 if held is None else held.revision + 1
        self._links[key] = _Link(int(previous_epoch), T, float(sigma_m), float(sigma_deg), revision)
        return True

    def observe_estimate(self, estimate: EngineEstimate) -> None:
        """An engine's pose of a frame, valid or not (a lost engine stops counting at once)."""
        frames = self._estimates.setdefault(estimate.engine, {})
        restarted = _restart_if_back(frames, estimate.frame_seq, self.settings.history_frames)
        frames[estimate.frame_seq] = estimate
        newest = self._current.get(estimate.engine)
        if newest is None or estimate.frame_seq >= newest[0] or restarted:
            self._current[estimate.engine] = (estimate.frame_seq, estimate.map_epoch)
        _keep_recent(frames, self._current[estimate.engine][0] - self.settings.history_frames)

    def forget(self, engine: str) -> None:
        """Stop counting ``engine`` (no longer read); its alignments and links stay for when it is read again."""
        self._estimates.pop(engine, None)
        self._current.pop(engine, None)

    def placement(self, engine: str, epoch: int, now_ns: int) -> Placement | None:
        """Where (engine, epoch) sits in the space: its own alignment, else inherited through its epoch links."""
        s = self.settings
        T_prev_epoch = None  # T_local(epoch reached)_local(epoch asked); None: the same epoch
        var_m = var_deg = 0.0
        links: list[tuple[int, int]] = []
        for _ in range(s.max_link_depth + 1):
            held = self._alignments.get((engine, epoch))
            if held is not None:
                if not held.valid:
                    return None
                stale_s = max((now_ns - held.received_ns) * 1e-9 - s.stale_after_s, 0.0)
                sigma_m = float(np.sqrt(held.sigma_m**2 + var_m)) + s.stale_growth_m_per_s * stale_s
                sigma_deg = float(np.sqrt(held.sigma_deg**2 + var_deg))
                T_global_local = held.T_global_local if T_prev_epoch is None else held.T_global_local @ T_prev_epoch
                return Placement(T_global_local, sigma_m, sigma_deg, ((epoch, held.version), *links))
            link = self._links.get((engine, epoch))
            if link is None:
                return None
            T_prev_epoch = link.T_previous_current if T_prev_epoch is None else link.T_previous_current @ T_prev_epoch
            var_m += link.sigma_m**2
            var_deg += link.sigma_deg**2
            links.append((epoch, link.revision))
            epoch = link.previous_epoch
        return None  # the links run in a cycle

    def update(self, frame_seq: int, T_out_body: np.ndarray, now_ns: int, out_frame: str = "") -> GlobalOutput:
        """The output's placement at frame ``frame_seq``, where the output stands at ``T_out_body`` in its frame
        ``out_frame`` (a name: poses of different names are in different frames); ``now_ns`` on the clock of the
        alignments' ``received_ns``."""
        s = self.settings
        T_out_body = np.asarray(T_out_body, float)
        frame_changed = self._out_frame is not None and out_frame != self._out_frame
        if frame_changed:
            self._out.clear()  # poses of the old frame cannot pair with engine poses into the new one
        _restart_if_back(self._out, frame_seq, s.history_frames)
        self._out_frame = out_frame
        self._out[frame_seq] = T_out_body
        _keep_recent(self._out, frame_seq - s.history_frames)

        fused = self._fused_target(frame_seq, T_out_body, now_ns)
        if fused is None:
            if self._basis is not None:
                self._bump()
            self.T_global_out = self._T_global_target = self._basis = None
            return GlobalOutput(False, None, self.version, 0.0)
        T_global_target, sigma_m, basis, engines = fused
        basis = (out_frame, basis)
        if basis != self._basis:
            self._bump()
            self._basis = basis
        remaining_m = 0.0
        if self.T_global_out is None:
            self.T_global_out = T_global_target
        else:
            T_global_out = self.T_global_out
            if frame_changed:  # keep the displayed pose's offset from the target: T_global'_global, frame-free
                T_global_out = T_global_out @ _inverse(self._T_global_target) @ T_global_target
            T_out_display = T_out_body @ self._T_body_display
            self.T_global_out, remaining_m = self._toward(T_global_out, T_global_target, T_out_display)
        self._T_global_target = T_global_target
        return GlobalOutput(True, self.T_global_out, self.version, sigma_m + remaining_m, engines)

    def _bump(self) -> None:
        self.version = self.version % (_VERSION_MOD - 1) + 1

    def _paired(self, engine: str, frame_seq: int) -> tuple[EngineEstimate, int] | None:
        """The engine's newest pose at a frame the output stood at (at or before ``frame_seq``), if it counts."""
        frames = self._estimates.get(engine, {})
        for frame in range(frame_seq, frame_seq - self.settings.max_lag_frames - 1, -1):
            estimate = frames.get(frame)
            if estimate is None or frame not in self._out:
                continue
            if not estimate.pose_valid or not estimate.metric or estimate.T_local_body is None:
                return None  # lost or not metric at its newest answer: not counted, even if it was earlier
            if estimate.map_epoch != self._current[engine][1]:
                return None  # the engine has moved on to another map since
            return estimate, frame
        return None

    def _fused_target(self, frame_seq: int, T_out_body: np.ndarray, now_ns: int):
        """(T_global_out target, sigma_m, basis, engines) from the engines placed at this frame, or None."""
        s = self.settings
        bodies, w_m, w_deg, sigmas, basis = [], [], [], [], []
        for engine in sorted(self._estimates):
            paired = self._paired(engine, frame_seq)
            if paired is None:
                continue
            estimate, frame = paired
            placed = self.placement(engine, estimate.map_epoch, now_ns)
            if placed is None:
                continue
            T_global_body = placed.T_global_local @ estimate.T_local_body
            if frame != frame_seq:  # the body now, as this engine's pose of an earlier frame places the output
                T_global_body = T_global_body @ _inverse(self._out[frame]) @ T_out_body
            bodies.append(T_global_body)
            w_m.append(1.0 / (placed.sigma_m**2 + s.sigma_floor_m**2))
            w_deg.append(1.0 / (placed.sigma_deg**2 + s.sigma_floor_deg**2))
            sigmas.append(placed.sigma_m)
            basis.append((engine, estimate.map_epoch, placed.basis))
        if not bodies:
            return None
        engines = tuple(b[0] for b in basis)
        if len(bodies) == 1:
            return bodies[0] @ _inverse(T_out_body), sigmas[0], tuple(basis), engines
        w_m, w_deg = np.array(w_m) / sum(w_m), np.array(w_deg) / sum(w_deg)
        positions = np.array([T[:3, 3] for T in bodies])
        p_global_body = w_m @ positions
        R0 = bodies[0][:3, :3]
        omega = np.zeros(3)
        for w, T in zip(w_deg[1:], bodies[1:]):
            omega += w * _log(R0.T @ T[:3, :3])
        T_global_body = make_transform(R0 @ _exp(omega), p_global_body)
        spread_m2 = float(w_m @ np.sum((positions - p_global_body) ** 2, axis=1))
        sigma_m = float(np.sqrt(float(w_m @ np.array(sigmas)) ** 2 + spread_m2))
        return T_global_body @ _inverse(T_out_body), sigma_m, tuple(basis), engines

    def _toward(self, T_global_out: np.ndarray, T_global_target: np.ndarray, T_out_body: np.ndarray):
        """One frame's step of the displayed pose (``T_out_body``: the output frame's body, or its camera) toward
        the target's: (new T_global_out, distance left)."""
        s = self.settings
        T_global_body, T_target_body = T_global_out @ T_out_body, T_global_target @ T_out_body
        dp = T_target_body[:3, 3] - T_global_body[:3, 3]
        distance_m = float(np.sqrt(dp @ dp))
        omega = _log(T_target_body[:3, :3] @ T_global_body[:3, :3].T)  # in the space's frame, about the body
        angle_rad = float(np.sqrt(omega @ omega))
        max_rad = np.deg2rad(s.max_step_deg)
        if distance_m <= s.max_step_m and angle_rad <= max_rad:
            return T_global_target, 0.0
        if distance_m > s.max_step_m:
            dp = dp * (s.max_step_m / distance_m)
        if angle_rad > max_rad:
            omega = omega * (max_rad / angle_rad)
        T_stepped = make_transform(_exp(omega) @ T_global_body[:3, :3], T_global_body[:3, 3] + dp)
        return T_stepped @ _inverse(T_out_body), max(distance_m - s.max_step_m, 0.0)


def _restart_if_back(by_frame: dict[int, object], frame: int, history_frames: int) -> bool:
    """Forget every entry if ``frame`` is far before the newest (the device numbers its frames afresh): whether so."""
    if by_frame and frame < next(reversed(by_frame)) - history_frames:
        by_frame.clear()
        return True
    return False


def _keep_recent(by_frame: dict[int, object], oldest: int) -> None:
    """Drop entries of frames before ``oldest`` from the front (the oldest first, as they mostly arrive in order:
    a straggler goes once the entries before it have)."""
    while by_frame:
        first = next(iter(by_frame))
        if first >= oldest:
            return
        del by_frame[first]
