"""The global map of one space, without the bus: keyframes and engine poses in, alignments and anchors out.

Pure (numpy, gtsam, the parts of this package): no bus, no threads, no clock of its own (callers pass the time),
so every behaviour is testable from recorded keyframes. ``SpaceMap`` strings the parts together:

* a metric keyframe of a map becomes a graph *node* when it is far enough from the map's last node
  (``node_spacing_*``): nodes are what is indexed for place recognition, kept with their descriptors and
  placed by the graph; the others only move the map's newest pose;
* a keyframe is converted (keypoints, descriptors: ``PendingKeyframe``) only if it becomes a node or is looked up;
* a new node's keypoints without a landmark are matched to those of the few nodes before it and triangulated
  (``triangulate``): an engine's own landmarks are often too few for verification to count on;
* every node (and, while its map floats, every keyframe) is looked up in the retrieval among the other maps'
  nodes (not its own map's, nor its device's of the last ``same_device_gap_s``: ties relate those), and the best
  candidates verified (``verify``);
* a verified match between two placed maps is accepted when it agrees with the graph (``consistency_*``), one
  per node and other map at most (candidates of a map the node already matched are not verified); one
  that would place a floating map is kept as evidence until a second match agrees with it (``merge_agreement_*``)
  from another place (``merge_distinct_m`` between the two matches' inlier landmarks), and then both are
  accepted; so is one between placed maps that would move them more than ``correction_alone_*``; matches
  between two floating maps wait, and become such evidence once one of the two is placed;
* the engines of a device are tied by their poses of shared frames (``ties``); an epoch's ``EpochLink`` links it to
  the previous one, which also places it at once, before it has a node;
* anchors are kept relative to nodes (``anchors``) and follow the graph;
* nodes without descriptors beyond ``max_bare_nodes`` are folded into the nodes before them (``fold_nodes``);
* an ended map's keyframe of a view a live or newer map holds gives its descriptors up (``coverage``), so a space
  walked by map after map (a device whose engine keeps starting anew) holds about one keyframe a view; an ended
  map left with no keyframe and no anchor is bridged (its edges to other maps composed through it) and removed.

What changed since the caller last asked (alignments to publish, anchors put or removed, what to persist) comes out
of ``alignments_due``, ``take_anchor_changes`` and ``changes``.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from arcoord.common.geometry import invert_transform
from arcoord.globalmap.anchors import Anchor, AnchorBook, AnchorError, check_anchor_id, check_pose
from arcoord.globalmap.coverage import HeldViews, redundant
from arcoord.globalmap.graph import EdgeKind, GraphSettings, SpaceGraph, pose_difference, relative
from arcoord.globalmap.retrieval import Retrieval
from arcoord.globalmap.store import KeyframeStore, MapKey, PendingKeyframe, StoredKeyframe
from arcoord.globalmap.ties import DevicePoses
from arcoord.globalmap.triangulate import (
    IDS_PER_NODE,
    TriangulateSettings,
    baseline_m,
    extend,
    first_id,
    is_triangulated,
)
from arcoord.globalmap.verify import Camera, Points, VerifySettings, View, solver, verify

log = logging.getLogger(__name__)

RESTART_FRAMES = 30  # a map's keyframe this many frames older than its newest, with a smaller id: a new process
RETIRED_EPOCH_BASE = 1 << 31  # ended maps kept under epochs from here (engine epochs stay far below)


def _pair(a: MapKey, b: MapKey) -> tuple[MapKey, MapKey]:
    return (a, b) if a < b else (b, a)


def _view(keyframe: StoredKeyframe) -> View:
    fx, fy, cx, cy = keyframe.intrinsics_px
    return View(keyframe.keypoints_px, keyframe.descriptors, Camera(fx, fy, cx, cy))


@dataclass(frozen=True)
class SpaceSettings:
    node_spacing_m: float = 0.15  # a keyframe this far from its map's last node becomes a node ...
    node_spacing_deg: float = 10.0  # ... or turned this far from it
    # a keyframe of a view its map already holds (a revisit) becomes a node without descriptors, at most this
    # often: the map's newest correction stays fresh while what it keeps stays bounded
    revisit_node_interval_s: float = 2.0
    # nodes without descriptors (revisits, evicted keyframes) are kept up to this many (or half as many more than
    # the last fold kept); beyond it, all but each map's newest few are folded into the nodes before them, so a
    # room walked for hours keeps a graph of its size, and the graph's native memory follows it
    max_bare_nodes: int = 100
    bare_nodes_kept_per_map: int = 3
    # a map without keyframes or poses for this long has ended: its folds keep only its first and newest nodes
    map_ended_after_s: float = 30.0
    # an ended map down to this many keyframes gives up views that others hold within twice the spacing: a lap's
    # map that keeps one or two views in the gaps of newer laps would otherwise stay, with its nodes and edges
    thin_map_keyframes: int = 4
    max_constraint_records: int = 2_000  # the audit of accepted constraints keeps this many newest in memory
    candidates: int = 3  # retrieved keyframes verified per query
    local_map_nodes: int = 4  # a candidate's landmarks with those of this many nodes of its map on each side ...
    # ... and this many for a floating map's queries: its placement is what its user waits for, and more of the
    # candidate's surroundings matched places it sooner (refining placed maps at this width costs twice the CPU)
    local_map_nodes_floating: int = 8
    # a new node's free keypoints are matched and triangulated with those of this many nodes before it (0: off)
    triangulate_with: int = 2
    triangulate: TriangulateSettings = TriangulateSettings()
    # a match is verified both ways (the query's keypoints on the candidate's landmarks, and back): the two
    # relative poses must agree this well
    two_way_m: float = 0.05
    two_way_deg: float = 1.0
    # the way back confirms rather than decides: it needs fewer inliers and may be pinned down less well
    two_way: VerifySettings = VerifySettings(min_inliers=15, min_quadrants=2, max_sigma_m=0.05)
    floating_query_interval_s: float = 0.0  # a floating map queries every keyframe (at most this often)
    placed_query_interval_s: float = 0.5  # a placed map queries its nodes at most this often ...
    placed_queries_per_s: float = 6.0  # ... and a space's active placed maps together at most this often
    same_device_gap_s: float = 2.0
    match_sigma_floor_m: float = 0.01  # a match edge's uncertainty: its PnP's, at least this
    match_sigma_floor_deg: float = 0.2
    consistency_m: float = 0.3
    consistency_deg: float = 5.0
    # a match between placed maps that disagrees with the graph by more than this needs a second that agrees with
    # it, as a first merge does: one alone that is this far off is more often a near-alias than drift
    correction_alone_m: float = 0.06
    correction_alone_deg: float = 1.5
    merge_agreement_m: float = 0.10
    merge_agreement_deg: float = 2.0
    merge_distinct_m: float = 0.3
    merge_distinct_engine_points: int = 15  # a match's place: its inliers on engine landmarks when it has this many
    evidence_kept_s: float = 20.0
    tie_interval_s: float = 1.0
    tie_sigma_m: float = 0.005
    tie_sigma_deg: float = 0.2
    tie_max_age_s: float = 1.0  # the other engine's last node at most this much older
    publish_interval_s: float = 1.0
    publish_min_change_m: float = 1e-3
    publish_min_change_deg: float = 0.05
    verify: VerifySettings = VerifySettings()
    graph: GraphSettings = GraphSettings()


@dataclass
class MapMeta:
    """What the space knows of one map besides its nodes."""

    key: MapKey
    gravity_aligned: bool = False
    newest_keyframe_id: int = -1
    newest_frame_seq: int = -1
    newest_T_local_cam: np.ndarray | None = None
    newest_stamp_ns: int = 0
    last_query_s: float = -np.inf
    last_activity_s: float = -np.inf  # a keyframe or a pose
    link: tuple[int, np.ndarray, float, float] | None = None  # (previous epoch, T_previous_current, sigma m, deg)
    via: str = ""
    published: tuple[np.ndarray, bool] | None = None  # what was last published: (T_global_local, valid)
    published_s: float = -np.inf
    version: int = 0
    keyframes: int = 0


@dataclass(frozen=True, eq=False)
class AlignmentOut:
    """One map's placement to publish (the bus ``Alignment``)."""

    key: MapKey
    valid: bool
    T_global_local: np.ndarray
    version: int
    sigma_m: float
    sigma_deg: float
    constraints: int
    residual_m: float
    keyframe_id: int
    via: str


@dataclass(frozen=True, eq=False)
class Evidence:
    """A verified match that would place a floating map, waiting for a second that agrees."""

    floating: MapKey
    T_global_local: np.ndarray  # where it would put the floating map (between placed maps: the later in key order)
    kind_args: tuple  # (a, b, T_a_b, inliers, sigma_m, sigma_deg): the edge it stands for
    points_global_m: np.ndarray  # centroid of its inlier landmarks, in the global frame
    stamp_s: float


@dataclass(frozen=True, eq=False)
class ConstraintRecord:
    """An accepted cross-map constraint, for audits and benchmarks (camera to camera, T_a_b)."""

    constraint_id: int
    kind: str
    map_a: MapKey
    frame_seq_a: int
    map_b: MapKey
    frame_seq_b: int
    T_a_b: np.ndarray
    inliers: int
    accepted_unix_ms: int


@dataclass(frozen=True, eq=False)
class AnchorRequestIn:
    """An anchor request, as the bus's AnchorRequest says it (poses as 4x4, payload None when absent)."""

    op: str  # HOST, RESOLVE, UPDATE, DELETE, LIST
    device: str = ""
    anchor_id: str = ""
    frame_seq: int = 0
    T_cam_anchor: np.ndarray | None = None
    T_global_anchor: np.ndarray | None = None
    payload: bytes | None = None
    ttl_s: float = 0.0
    if_match: str = ""
    attributes: dict | None = None
    replace_attributes: bool = False


@dataclass(frozen=True, eq=False)
class AnchorResult:
    status: str  # OK or AnchorError's statuses
    message: str = ""
    anchors: tuple[Anchor, ...] = ()


@dataclass
class Changes:
    """What changed since ``take_changes`` was last called (what persistence writes)."""

    nodes: set[int] = field(default_factory=set)
    edges: set[int] = field(default_factory=set)
    keyframes: set[tuple[MapKey, int]] = field(default_factory=set)
    removed_keyframes: set[tuple[MapKey, int]] = field(default_factory=set)
    removed_nodes: set[int] = field(default_factory=set)
    removed_edges: set[int] = field(default_factory=set)
    anchors: set[str] = field(default_factory=set)
    removed_anchors: set[str] = field(default_factory=set)
    removed_devices: set[str] = field(default_factory=set)
    removed_maps: set[MapKey] = field(default_factory=set)
    retired: dict[MapKey, MapKey] = field(default_factory=dict)  # old key -> the key its map is kept under
    estimates: bool = False
    maps: set[MapKey] = field(default_factory=set)

    def __bool__(self) -> bool:
        return bool(self.nodes or self.edges or self.keyframes or self.removed_keyframes or self.removed_nodes
                    or self.removed_edges or self.anchors
                    or self.removed_anchors or self.removed_devices or self.retired or self.estimates
                    or self.maps)  # fmt: skip


class SpaceMap:
    """The global map of ``space`` (see the module docstring)."""

    def __init__(self, space: str, retrieval: Retrieval, settings: SpaceSettings = SpaceSettings(),
                 max_anchors: int = 10_000, anchor_ttl_s: float = 7 * 24 * 3600.0,
                 max_keyframes_per_map: int = 2000):  # fmt: skip
        self.space = space
        self.settings = settings
        self.retrieval = retrieval
        self.store = KeyframeStore(max_keyframes_per_map)
        self.graph = SpaceGraph(settings.graph)
        self.anchors = AnchorBook(max_anchors, anchor_ttl_s)
        self.meta: dict[MapKey, MapMeta] = {}
        self.node_of: dict[tuple[MapKey, int], int] = {}  # (map, keyframe id) -> node
        self.poses: dict[str, DevicePoses] = {}
        self.T_body_cam: dict[str, np.ndarray] = {}
        # matches waiting for a second that agrees: by the floating map, or by the two placed maps they would correct
        self.evidence: dict[tuple[MapKey, ...], list[Evidence]] = {}
        self.constraints: list[ConstraintRecord] = []
        self.counts: Counter[str] = Counter()
        self.frame_fixed_unix_ms = 0
        self._last_tie_s: dict[tuple[MapKey, MapKey], float] = {}
        self._pnp = solver(settings.verify.solver)
        self._anchor_puts: dict[str, Anchor] = {}
        self._anchor_deletes: dict[str, str] = {}  # id -> reason
        self._changes = Changes()
        self._next_constraint = 1
        self._retired = 0
        self._views: dict[MapKey, dict[tuple[int, int, int], list[int]]] = {}  # nodes with descriptors, by cell
        self._floating_matches: list[tuple[tuple, np.ndarray, float]] = []  # (edge args, inlier points, stamp s)
        self.retrieval_seconds: list[float] = []  # each query's, until a caller takes them (metrics)
        self._last_code: tuple[StoredKeyframe | None, object, float] = (None, None, 0.0)
        # which maps were placed and which had ended when ``_give_up_covered`` last looked (it looks when that changes)
        self._coverage_seen: tuple[frozenset[MapKey], frozenset[MapKey]] = (frozenset(), frozenset())
        self._coverage_checked_s = 0.0
        self._bare_after_fold = 0

    # -- keyframes -----------------------------------------------------------------------------------

    def add_keyframe(self, device: str, engine: str, map_epoch: int, keyframe: StoredKeyframe | PendingKeyframe,
                     now_s: float, now_unix_ms: int) -> None:  # fmt: skip
        """A keyframe from the bus: a node if far enough from its map's last, looked up, placed, followed. A
        ``PendingKeyframe`` is converted only if it becomes a node or is looked up (``MapStoreError`` if it is not
        valid then)."""
        key = MapKey(device, engine, int(map_epoch))
        if not keyframe.metric:
            self.counts["keyframes_not_metric"] += 1  # only metric maps are placed (PnP gives their own scale)
            return
        meta = self.meta.get(key)
        if meta is not None and meta.newest_frame_seq > keyframe.frame_seq + RESTART_FRAMES and (
            keyframe.keyframe_id < meta.newest_keyframe_id
        ):
            self._retire(key)  # a new engine process on the same key (the device registered again): a new map
            meta = None
        if meta is None:
            meta = self.meta[key] = MapMeta(key, gravity_aligned=keyframe.gravity_aligned)
        meta.newest_keyframe_id, meta.newest_T_local_cam = keyframe.keyframe_id, keyframe.T_local_cam
        meta.newest_frame_seq = keyframe.frame_seq
        meta.newest_stamp_ns, meta.last_activity_s = keyframe.capture_stamp_ns, now_s
        meta.keyframes += 1
        self.T_body_cam[device] = np.asarray(keyframe.T_body_cam, float)
        self.counts["keyframes"] += 1
        node_id, keyframe = self._maybe_node(key, keyframe, now_s, now_unix_ms)
        state = self.graph.maps.get(key)
        floating = state is None or not state.placed
        if (node_id is not None or floating) and now_s - meta.last_query_s >= (
            self.settings.floating_query_interval_s if floating else self._placed_query_interval(now_s)
        ):
            meta.last_query_s = now_s
            self._recognise(key, keyframe.full(), node_id, now_s, now_unix_ms)
        if self._floating_matches:
            self._replay_floating(now_s, now_unix_ms)
        if now_s - self._coverage_checked_s >= self.settings.map_ended_after_s / 4:
            self._coverage_checked_s = now_s
            seen = (frozenset(k for k, m in self.graph.maps.items() if m.placed),
                    frozenset(k for k in self.graph.maps if self._ended(k, now_s)))  # fmt: skip
            if seen != self._coverage_seen:
                self._coverage_seen = seen
                self._give_up_covered(now_s)
        most = self.settings.max_bare_nodes
        if len(self.graph.nodes) - len(self.retrieval) > max(most, self._bare_after_fold + most // 2):
            self._drop_spent_maps(now_s)
            self._fold_bare_nodes(now_s)
        self._settle()

    def _placed_query_interval(self, now_s: float) -> float:
        """How often a placed map may query now: its own bound, or the space's budget shared by its active placed
        maps (a keyframe or pose in the last few seconds)."""
        s = self.settings
        active = sum(1 for k, m in self.meta.items() if now_s - m.last_activity_s < 5.0
                     and k in self.graph.maps and self.graph.maps[k].placed)  # fmt: skip
        return max(s.placed_query_interval_s, active / s.placed_queries_per_s)

    def _fold_bare_nodes(self, now_s: float) -> None:
        """Fold the nodes without descriptors, but each live map's newest few, into the nodes before them (the
        graph keeps its size while devices walk where they have been): their edges and anchors move to those
        nodes. An ended map keeps only its first and newest."""
        s = self.settings
        indexed = self.retrieval.refs()
        drop = set()
        for key, state in self.graph.maps.items():
            kept = 1 if self._ended(key, now_s) else s.bare_nodes_kept_per_map
            drop.update(n for n in state.nodes[1 : -kept or None] if n not in indexed)
        keys = {n: (self.graph.nodes[n].map_key, self.graph.nodes[n].keyframe_id) for n in drop}
        folded, edges_removed = self.graph.fold_nodes(drop)
        for n in folded:
            self.node_of.pop(keys[n], None)
        for anchor in self.anchors.rehome(folded):
            self._anchor_puts[anchor.anchor_id] = anchor
            self._changes.anchors.add(anchor.anchor_id)
        self.evidence = {k: [e for e in v if e.kind_args[0] not in folded and e.kind_args[1] not in folded]
                         for k, v in self.evidence.items()}  # fmt: skip
        self._changes.removed_nodes.update(folded)
        self._changes.removed_edges.update(edges_removed)
        self._changes.estimates = True
        self._bare_after_fold = len(self.graph.nodes) - len(self.retrieval)
        self.evidence = {k: v for k, v in self.evidence.items() if v and now_s - v[-1].stamp_s <= s.evidence_kept_s}
        self.counts["nodes_folded"] += len(folded)
        self.counts["folds"] += 1
        log.info("space %s: %d nodes without descriptors folded; %d nodes left", self.space, len(folded),
                 len(self.graph.nodes))  # fmt: skip

    def _retire(self, key: MapKey) -> None:
        """Keep an ended map of an engine under an epoch of its own (``RETIRED_EPOCH_BASE`` up), so the key it had
        starts afresh; its nodes, keyframes and anchors stay, and it is no longer published."""
        retired = MapKey(key.device, key.engine, RETIRED_EPOCH_BASE + self._retired)
        self._retired += 1
        self.graph.rename_map(key, retired)
        self.store.rename_map(key, retired)
        if key in self._views:
            self._views[retired] = self._views.pop(key)
        self.node_of = {((retired if k == key else k), kf): n for (k, kf), n in self.node_of.items()}
        meta = self.meta.pop(key)
        meta.key, meta.published, meta.link = retired, None, None
        self.meta[retired] = meta
        self.evidence = {k: v for k, v in self.evidence.items() if key not in k}
        self._changes.nodes.update(self.graph.maps[retired].nodes if retired in self.graph.maps else ())
        self._changes.maps.update((key, retired))
        self._changes.retired[key] = retired
        self.counts["maps_retired"] += 1
        log.info("space %s: %s restarted; its old map is kept as %s", self.space, key, retired)

    def _maybe_node(self, key: MapKey, keyframe: StoredKeyframe | PendingKeyframe, now_s: float,
                    now_unix_ms: int) -> tuple[int | None, StoredKeyframe | PendingKeyframe]:  # fmt: skip
        """(the keyframe's node, or None if it is culled; the keyframe, converted if it became a node)."""
        s = self.settings
        state = self.graph.maps.get(key)
        revisit = False
        if state is not None and state.nodes:
            last = self.graph.nodes[state.nodes[-1]]
            moved_m, turned_deg = pose_difference(last.T_local_cam, keyframe.T_local_cam)
            if moved_m < s.node_spacing_m and turned_deg < s.node_spacing_deg:
                self.counts["keyframes_culled"] += 1
                return None, keyframe
            revisit = self._held_view(key, keyframe.T_local_cam)
            if revisit and (keyframe.capture_stamp_ns - last.stamp_ns) * 1e-9 < s.revisit_node_interval_s:
                self.counts["keyframes_culled"] += 1
                return None, keyframe
        keyframe = keyframe.full()
        first = state is None or not state.nodes
        had_frame = self.graph.frame_node is not None
        node = self.graph.add_node(key, keyframe.keyframe_id, keyframe.T_local_cam, keyframe.gravity_aligned, True,
                                   keyframe.frame_seq, keyframe.capture_stamp_ns)  # fmt: skip
        if not had_frame and self.graph.frame_node is not None:
            self.frame_fixed_unix_ms = now_unix_ms
            self.meta[key].via = "space_frame"
            log.info("space %s: frame fixed at %s keyframe %d", self.space, key, keyframe.keyframe_id)
        self.node_of[(key, keyframe.keyframe_id)] = node.node_id
        self._changes.nodes.add(node.node_id)
        self._changes.maps.add(key)
        if revisit:
            self.counts["revisit_nodes"] += 1
        else:  # a view the map did not hold: kept with its descriptors, and indexed
            self.store.add(key.device, key.engine, key.map_epoch, keyframe)
            keyframe = self._triangulate(key, node.node_id, keyframe)
            for evicted in self.store.take_evicted(key):
                self._give_up_descriptors(key, self.node_of.get((key, evicted), -1), evicted)
            self.retrieval.add_code(node.node_id, self._code(keyframe)[0])
            self._changes.keyframes.add((key, keyframe.keyframe_id))
            self._views.setdefault(key, {}).setdefault(self._cell(keyframe.T_local_cam), []).append(node.node_id)
        if first:
            self._link_first_node(key, node.node_id, now_unix_ms)
        self._tie(key, node.node_id, now_s, now_unix_ms)
        return node.node_id, keyframe

    def _triangulate(self, key: MapKey, node_id: int, keyframe: StoredKeyframe) -> StoredKeyframe:
        """The new node's keyframe, and those of the few nodes before it, with the landmarks triangulated between
        them (``triangulate``): the engine's own are too few to verify matches on."""
        s = self.settings
        if not s.triangulate_with or not keyframe.metric or len(keyframe) >= IDS_PER_NODE:
            return keyframe
        next_id, paired = first_id(node_id), 0
        for n in reversed(self.graph.maps[key].nodes[:-1][-4 * s.triangulate_with :]):
            old = self.store.get(key, self.graph.nodes[n].keyframe_id)
            if old is None or baseline_m(keyframe, old) < s.triangulate.min_baseline_m:
                continue
            keyframe, extended, next_id = extend(keyframe, old, next_id, s.triangulate)
            if extended is not old:
                self.store.add(key.device, key.engine, key.map_epoch, extended)
                self._changes.keyframes.add((key, extended.keyframe_id))
            paired += 1
            if paired >= s.triangulate_with:
                break
        self.counts["landmarks_triangulated"] += next_id - first_id(node_id)
        self.store.add(key.device, key.engine, key.map_epoch, keyframe)
        return keyframe

    def _code(self, keyframe: StoredKeyframe) -> tuple[object, float]:
        """(the retrieval's code of a keyframe, seconds it took): worked out once for both its node's indexing and
        its query."""
        if self._last_code[0] is not keyframe:
            started = time.perf_counter()
            code = self.retrieval.encode(keyframe.descriptors)
            self._last_code = (keyframe, code, time.perf_counter() - started)
        return self._last_code[1], self._last_code[2]

    def _cell(self, T_local_cam: np.ndarray) -> tuple[int, int, int]:
        return tuple(np.floor(T_local_cam[:3, 3] / self.settings.node_spacing_m).astype(int).tolist())

    def _give_up_descriptors(self, key: MapKey, node_id: int, keyframe_id: int) -> None:
        """Node ``node_id`` of ``key`` goes on without its keyframe (evicted, or its view held by an older map):
        out of the retrieval, the view index and the store."""
        self.retrieval.remove(node_id)
        for cell in self._views.get(key, {}).values():
            if node_id in cell:
                cell.remove(node_id)
        self.store.remove(key, keyframe_id)
        self._changes.removed_keyframes.add((key, keyframe_id))

    def _give_up_covered(self, now_s: float) -> None:
        """The nodes of ended maps whose view a live or newer placed map holds give their descriptors up
        (``coverage.redundant``): a space walked by map after map keeps one keyframe a view, the newest."""
        s = self.settings
        ids = sorted(n for n in self.retrieval.refs() if self.graph.placed(n))
        labels: dict[MapKey, int] = {}
        maps = [labels.setdefault(self.graph.nodes[n].map_key, len(labels)) for n in ids]
        live = {k: not self._ended(k, now_s) for k in labels}
        held = Counter(maps)
        thin = [label for key, label in labels.items() if not live[key] and held[label] <= s.thin_map_keyframes]
        views = HeldViews.of(ids, maps, [live[self.graph.nodes[n].map_key] for n in ids],
                             (self.graph.estimate(n) for n in ids))  # fmt: skip
        covered = redundant(views, s.node_spacing_m, s.node_spacing_deg, thin)
        for node_id in covered:
            node = self.graph.nodes[node_id]
            self._give_up_descriptors(node.map_key, node_id, node.keyframe_id)
        if covered:
            self.counts["keyframes_given_up"] += len(covered)
            log.debug("space %s: %d keyframes of ended maps given up", self.space, len(covered))

    def _drop_spent_maps(self, now_s: float) -> None:
        """Remove the ended maps that hold nothing any more (no keyframe with descriptors, no anchor), oldest first:
        each is bridged first (``SpaceGraph.bridge``: its edges to other maps composed through it), and goes if
        every placed node left still reaches the space's frame. The frame moves to the oldest placed node of a map
        kept if its own map goes, held at that node's current pose: nothing placed moves. What is left of a space
        walked by map after map stays the size of the space, not of its history."""
        if self.graph.frame_node is None:
            return
        indexed = self.retrieval.refs()
        anchored = {a.node_id for a in self.anchors.all()}
        placed = {n for n in self.graph.nodes if self.graph.placed(n)}
        candidates = [(key, set(state.nodes)) for key, state in sorted(self.graph.maps.items(),
                                                                        key=lambda item: item[1].nodes[:1])
                      if self._ended(key, now_s) and not set(state.nodes) & (indexed | anchored)]  # fmt: skip
        frame = self.graph.frame_node
        if any(frame in nodes for _, nodes in candidates):
            frame = min(placed - set().union(*(nodes for _, nodes in candidates)), default=None)
            if frame is None:
                return
        spent: list[MapKey] = []
        without: set[int] = set()
        for key, nodes in candidates:
            self.graph.bridge(key)  # what reached the frame through it reaches it without it
            trial = without | nodes
            if placed - trial <= self.graph.reachable(frame, trial):
                spent.append(key)
                without = trial
        if not spent:
            return
        moved = frame != self.graph.frame_node and frame not in without
        removed_nodes, removed_edges = self.graph.remove_maps(spent, frame=frame)
        if moved:
            log.info("space %s: frame held at node %d of %s now", self.space, frame, self.graph.nodes[frame].map_key)
        gone = set(spent)
        for key in spent:
            self.meta.pop(key, None)
            self._views.pop(key, None)
            self.store.remove_map(key)
        self.node_of = {k: n for k, n in self.node_of.items() if k[0] not in gone}
        self.evidence = {k: v for k, v in self.evidence.items() if not gone & set(k)}
        self._last_tie_s = {k: t for k, t in self._last_tie_s.items() if not gone & set(k)}
        self._changes.removed_nodes.update(removed_nodes)
        self._changes.removed_edges.update(removed_edges)
        self._changes.removed_maps.update(spent)
        self._changes.estimates = True
        self.counts["maps_dropped"] += len(spent)
        log.info("space %s: %d ended maps that held nothing any more removed; %d maps left", self.space, len(spent),
                 len(self.graph.maps))  # fmt: skip

    def _ended(self, key: MapKey, now_s: float) -> bool:
        """Whether a map has had no keyframe or pose for ``map_ended_after_s``."""
        meta = self.meta.get(key)
        return meta is None or now_s - meta.last_activity_s > self.settings.map_ended_after_s

    def _held_view(self, key: MapKey, T_local_cam: np.ndarray) -> bool:
        """Whether the map keeps a node (with descriptors) of nearly this view (``node_spacing_*``)."""
        s = self.settings
        views = self._views.get(key, {})
        cx, cy, cz = self._cell(T_local_cam)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    for n in views.get((cx + dx, cy + dy, cz + dz), ()):
                        node = self.graph.nodes.get(n)
                        if node is None:
                            continue
                        moved_m, turned_deg = pose_difference(node.T_local_cam, T_local_cam)
                        if moved_m < s.node_spacing_m and turned_deg < s.node_spacing_deg:
                            return True
        return False

    # -- place recognition ---------------------------------------------------------------------------

    def _recognise(self, key: MapKey, keyframe: StoredKeyframe, node_id: int | None, now_s: float,
                   now_unix_ms: int) -> None:  # fmt: skip
        s = self.settings
        gap_ns = int(s.same_device_gap_s * 1e9)

        def allowed(ref) -> bool:
            node = self.graph.nodes.get(ref)
            if node is None or node.map_key == key:
                return False
            return node.map_key.device != key.device or abs(node.stamp_ns - keyframe.capture_stamp_ns) > gap_ns

        view = _view(keyframe)
        self.counts["queries"] += 1
        query_points = None
        code, encode_s = self._code(keyframe)
        started = time.perf_counter()
        candidates = self.retrieval.query_code(code, s.candidates, allowed)
        self.retrieval_seconds.append(encode_s + time.perf_counter() - started)  # the lookup with its encoding
        state = self.graph.maps.get(key)
        q_node = node_id if node_id is not None else (state.nodes[-1] if state is not None and state.nodes else None)
        width = s.local_map_nodes if state is not None and state.placed else s.local_map_nodes_floating
        for candidate in candidates:
            c_node = self.graph.nodes[candidate.ref]
            c_kf = self.store.get(c_node.map_key, c_node.keyframe_id)
            if c_kf is None:
                continue
            if q_node is not None and state.placed and self.graph.maps[c_node.map_key].placed and (
                self.graph.has_match(q_node, c_node.map_key)
            ):
                # a placed node keeps one match a placed map: more of the same place add little, and the graph (and
                # each of its updates) would grow with every minute two devices share a room
                self.counts["matches_not_needed"] += 1
                continue
            both_aligned = keyframe.gravity_aligned and c_kf.gravity_aligned
            result = verify(view, Points(*self._local_map(c_node, width)), s.verify, keyframe.T_local_cam,
                            both_aligned, pnp=self._pnp)  # fmt: skip
            self.counts[f"verify_{result.reason}"] += 1
            if not result.accepted:
                continue
            if query_points is None:
                query_points = self._query_points(key, keyframe, node_id, width)
            back = verify(_view(c_kf), query_points, s.two_way, c_kf.T_local_cam, both_aligned, pnp=self._pnp)
            if not back.accepted:
                self.counts[f"two_way_{back.reason}"] += 1
                continue
            T_forward = relative(c_kf.T_local_cam, result.T_local_cam)  # T_cam(c)_cam(query), both ways
            T_backward = relative(back.T_local_cam, keyframe.T_local_cam)
            off_m, off_deg = pose_difference(T_forward, T_backward)
            if off_m > s.two_way_m or off_deg > s.two_way_deg:
                self.counts["two_way_disagree"] += 1
                continue
            self._matched(key, keyframe, node_id, c_node.node_id, result, now_s, now_unix_ms)

    def _query_points(self, key: MapKey, keyframe: StoredKeyframe, node_id: int | None, width: int) -> Points:
        """The query's side for verifying back: its keyframe's landmarks and its map's local map around its node (or
        around the map's last node when it is none)."""
        state = self.graph.maps[key]
        anchor = self.graph.nodes[node_id if node_id is not None else state.nodes[-1]]
        positions, descriptors, ids = self._local_map(anchor, width)
        if node_id is None:
            own = keyframe.landmark_points()
            fresh = ~np.isin(own[2], ids)
            positions, descriptors, ids = (np.concatenate([a, b[fresh]]) for a, b in zip((positions, descriptors, ids),
                                                                                          own))  # fmt: skip
        return Points(positions, descriptors, ids)

    def _local_map(self, node, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The landmarks (positions, descriptors, ids) of a node's keyframe and its map's neighbouring nodes' (the
        same place seen a little before and after: more points to match), each landmark once."""
        nodes = self.graph.maps[node.map_key].nodes
        i = nodes.index(node.node_id)
        parts, seen = [], set()
        for n in [node.node_id] + nodes[max(0, i - width) : i] + nodes[i + 1 : i + 1 + width]:
            kf = self.store.get(node.map_key, self.graph.nodes[n].keyframe_id)
            if kf is None:
                continue
            positions, descriptors, ids = kf.landmark_points()
            fresh = np.array([int(lid) not in seen for lid in ids.tolist()], bool)
            seen.update(ids[fresh].tolist())
            parts.append((positions[fresh], descriptors[fresh], ids[fresh]))
        if not parts:
            return np.zeros((0, 3)), np.zeros((0, 32), np.uint8), np.zeros(0, np.int64)
        return tuple(np.concatenate([p[j] for p in parts]) for j in range(3))  # type: ignore[return-value]

    def _matched(self, key: MapKey, keyframe: StoredKeyframe, node_id: int | None, c_node_id: int, result,
                 now_s: float, now_unix_ms: int) -> None:  # fmt: skip
        """A verified match: the edge between the candidate's node and the query's (or its map's last node)."""
        s = self.settings
        c_node = self.graph.nodes[c_node_id]
        T_c_query = relative(c_node.T_local_cam, result.T_local_cam)  # T_cam(c)_cam(query)
        q_id = node_id if node_id is not None else self.graph.maps[key].nodes[-1]
        q_node = self.graph.nodes[q_id]
        T_query_q = relative(keyframe.T_local_cam, q_node.T_local_cam)  # within the query's map
        T_c_q = T_c_query @ T_query_q
        sigma_m = max(result.sigma_m, s.match_sigma_floor_m)
        sigma_deg = max(result.sigma_deg, s.match_sigma_floor_deg)
        edge_args = (c_node_id, q_id, T_c_q, result.inliers, sigma_m, sigma_deg)
        # where the match is, for telling two apart: its inliers on the engine's landmarks when it has enough (those
        # on the global map's own triangulations cover the whole view, and so move little with the camera)
        points = result.inlier_points_local_m
        engine = ~is_triangulated(result.inlier_landmark_ids)
        if engine.sum() >= s.merge_distinct_engine_points:
            points = points[engine]
        self._place_or_accept(edge_args, points, now_s, now_unix_ms)

    def _place_or_accept(self, edge_args: tuple, c_points: np.ndarray, now_s: float, now_unix_ms: int) -> None:
        """A verified match between a candidate's node and a query's (``edge_args``; ``c_points``: its inlier
        landmarks in the candidate map's frame): accepted between placed maps, evidence where it would place a
        floating one, kept for later between two floating maps."""
        s = self.settings
        c_node_id, q_id, T_c_q = edge_args[:3]
        c_node = self.graph.nodes[c_node_id]
        placed_c, placed_q = self.graph.placed(c_node_id), self.graph.placed(q_id)
        if placed_c and placed_q:
            predicted = relative(self.graph.estimate(c_node_id), self.graph.estimate(q_id))
            off_m, off_deg = pose_difference(predicted, T_c_q)
            if off_m > s.consistency_m or off_deg > s.consistency_deg:
                self.counts["matches_inconsistent"] += 1
            elif off_m <= s.correction_alone_m and off_deg <= s.correction_alone_deg:
                self._accept_match(*edge_args, now_unix_ms)
            else:
                # kept as where it would put the later of the two maps (in key order), whichever side queried
                book = tuple(sorted((c_node.map_key, self.graph.nodes[q_id].map_key)))
                fixed_id, moved_id, T_fixed_moved = c_node_id, q_id, T_c_q
                if c_node.map_key == book[1]:
                    fixed_id, moved_id, T_fixed_moved = q_id, c_node_id, invert_transform(T_c_q)
                T_global_mlocal = (self.graph.estimate(fixed_id) @ T_fixed_moved
                                   @ invert_transform(self.graph.nodes[moved_id].T_local_cam))  # fmt: skip
                centroid = (self.graph.estimate(c_node_id) @ invert_transform(c_node.T_local_cam)
                            @ np.r_[c_points.mean(axis=0), 1.0])[:3]  # fmt: skip
                evidence = Evidence(book[1], T_global_mlocal, edge_args, centroid, now_s)
                if self._corroborated(book, evidence, now_unix_ms):
                    self.counts["corrections_corroborated"] += 1
                else:
                    self.counts["corrections_waiting"] += 1
            return
        if not placed_c and not placed_q:
            # when one of the two is placed, this match is evidence for the other (``_replay_floating``)
            self.counts["matches_between_floating"] += 1
            self._floating_matches.append((edge_args, c_points, now_s))
            del self._floating_matches[:-64]
            return
        # one side floats: where would this put it?
        placed_id, floating_id = (c_node_id, q_id) if placed_c else (q_id, c_node_id)
        T_placed_floating = T_c_q if placed_c else invert_transform(T_c_q)
        T_global_fnode = self.graph.estimate(placed_id) @ T_placed_floating
        f_node = self.graph.nodes[floating_id]
        T_global_flocal = T_global_fnode @ invert_transform(f_node.T_local_cam)
        if placed_c:
            centroid = (self.graph.estimate(c_node_id) @ invert_transform(c_node.T_local_cam)
                        @ np.r_[c_points.mean(axis=0), 1.0])[:3]  # fmt: skip
        else:
            centroid = (T_global_flocal @ np.r_[c_points.mean(axis=0), 1.0])[:3]
        evidence = Evidence(f_node.map_key, T_global_flocal, edge_args, centroid, now_s)
        if self._corroborated((f_node.map_key,), evidence, now_unix_ms):
            self.counts["merges"] += 1
        else:
            self.counts["merge_evidence"] += 1

    def _corroborated(self, book: tuple[MapKey, ...], evidence: Evidence, now_unix_ms: int) -> bool:
        """Whether a match kept under ``book`` (a floating map, or a pair of placed maps) agrees with ``evidence``
        (where they would put ``evidence.floating``) from another place; if one does, both are accepted and the
        book closed, else ``evidence`` is kept in it."""
        s = self.settings
        kept = [e for e in self.evidence.get(book, []) if evidence.stamp_s - e.stamp_s <= s.evidence_kept_s]
        for earlier in kept:
            off_m, off_deg = pose_difference(earlier.T_global_local, evidence.T_global_local)
            distinct = np.linalg.norm(earlier.points_global_m - evidence.points_global_m) >= s.merge_distinct_m
            if off_m <= s.merge_agreement_m and off_deg <= s.merge_agreement_deg and distinct:
                self.evidence.pop(book, None)
                self._accept_match(*earlier.kind_args, now_unix_ms)
                self._accept_match(*evidence.kind_args, now_unix_ms)
                return True
        kept.append(evidence)
        self.evidence[book] = kept[-16:]
        return False

    def _replay_floating(self, now_s: float, now_unix_ms: int) -> None:
        """The matches kept between two floating maps of which one is placed now: evidence for the other (two maps
        that matched each other before either was placed are placed together)."""
        s = self.settings
        kept = []
        for edge_args, c_points, stamp_s in self._floating_matches:
            a, b = edge_args[:2]
            if a not in self.graph.nodes or b not in self.graph.nodes or now_s - stamp_s > s.evidence_kept_s:
                continue
            if not self.graph.placed(a) and not self.graph.placed(b):
                kept.append((edge_args, c_points, stamp_s))
            elif not (self.graph.placed(a) and self.graph.placed(b)):
                self.counts["floating_matches_replayed"] += 1
                self._place_or_accept(edge_args, c_points, stamp_s, now_unix_ms)
        self._floating_matches = kept

    def _accept_match(self, a: int, b: int, T_a_b: np.ndarray, inliers: int, sigma_m: float, sigma_deg: float,
                      now_unix_ms: int) -> None:  # fmt: skip
        self._add_edge(EdgeKind.MATCH, a, b, T_a_b, sigma_m, sigma_deg, now_unix_ms, inliers)
        self.counts["matches_accepted"] += 1

    def _add_edge(self, kind: EdgeKind, a: int, b: int, T_a_b: np.ndarray, sigma_m: float, sigma_deg: float,
                  now_unix_ms: int, inliers: int = 0) -> None:  # fmt: skip
        placed_before = {k for k, m in self.graph.maps.items() if m.placed}
        self.graph.add_edge(kind, a, b, T_a_b, sigma_m, sigma_deg)
        for k, m in self.graph.maps.items():
            if m.placed and k not in placed_before:
                self._changes.nodes.update(m.nodes)
                meta = self.meta.get(k)
                if meta is not None:
                    meta.via = {"match": "match", "tie": "engine_tie", "link": "epoch_link"}[kind.value]
                self.evidence.pop((k,), None)
        na, nb = self.graph.nodes[a], self.graph.nodes[b]
        record = ConstraintRecord(self._next_constraint, kind.value, na.map_key, na.frame_seq, nb.map_key,
                                  nb.frame_seq, np.array(T_a_b), inliers, now_unix_ms)
        self.constraints.append(record)
        del self.constraints[: -self.settings.max_constraint_records]
        self._next_constraint += 1

    # -- ties and links ------------------------------------------------------------------------------

    def add_engine_pose(self, device: str, engine: str, map_epoch: int, frame_seq: int, T_local_body: np.ndarray,
                        metric: bool, gravity_aligned: bool, now_s: float,
                        link: tuple[int, np.ndarray, float, float] | None = None) -> None:  # fmt: skip
        """One engine pose of a device (what ties its engines and places anchors at its frames); ``link``: the
        pose's EpochLink (previous epoch, T_previous_current, sigma m, sigma deg)."""
        key = MapKey(device, engine, int(map_epoch))
        poses = self.poses.get(device)
        newest = poses.newest_frame() if poses is not None else None
        if poses is None or (newest is not None and newest > frame_seq + DevicePoses().frames_kept):
            poses = self.poses[device] = DevicePoses()  # a new session's frame numbers start again
        poses.add(int(frame_seq), key, T_local_body, metric, gravity_aligned)
        meta = self.meta.get(key)
        if metric:
            if meta is None:
                meta = self.meta[key] = MapMeta(key, gravity_aligned=gravity_aligned)
            meta.last_activity_s = now_s
            if link is not None and meta.link is None:
                meta.link = link
                self._changes.maps.add(key)

    def _link_first_node(self, key: MapKey, node_id: int, now_unix_ms: int) -> None:
        """The first node of an epoch linked to the previous one: a link edge to that epoch's last node."""
        meta = self.meta[key]
        if meta.link is None:
            return
        previous_epoch, T_prev_curr, sigma_m, sigma_deg = meta.link
        old = self.graph.maps.get(MapKey(key.device, key.engine, previous_epoch))
        if old is None or not old.nodes:
            return
        old_node = self.graph.nodes[old.nodes[-1]]
        new_node = self.graph.nodes[node_id]
        T = invert_transform(old_node.T_local_cam) @ T_prev_curr @ new_node.T_local_cam
        grown_m, grown_deg = self.graph._odometry_sigmas(T)
        self._add_edge(EdgeKind.LINK, old_node.node_id, node_id, T, sigma_m + grown_m, sigma_deg + grown_deg,
                       now_unix_ms)  # fmt: skip

    def _tie(self, key: MapKey, node_id: int, now_s: float, now_unix_ms: int) -> None:
        """Tie this node to the device's other engines' maps, through their poses of shared frames."""
        s = self.settings
        poses = self.poses.get(key.device)
        if poses is None:
            return
        node = self.graph.nodes[node_id]
        for other, state in list(self.graph.maps.items()):
            if other.device != key.device or other.engine == key.engine or not state.nodes:
                continue
            other_node = self.graph.nodes[state.nodes[-1]]
            if abs(other_node.stamp_ns - node.stamp_ns) > s.tie_max_age_s * 1e9:
                continue
            pair = _pair(key, other)
            placing = self.graph.placed(node_id) != self.graph.placed(other_node.node_id)
            if not placing and now_s - self._last_tie_s.get(pair, -np.inf) < s.tie_interval_s:
                continue
            tie = poses.tie(key, other)
            if tie is None:
                continue
            self._last_tie_s[pair] = now_s
            T = invert_transform(node.T_local_cam) @ tie.T_a_b @ other_node.T_local_cam
            self._add_edge(EdgeKind.TIE, node_id, other_node.node_id, T, s.tie_sigma_m + tie.sigma_m,
                           s.tie_sigma_deg + tie.sigma_deg, now_unix_ms)  # fmt: skip
            self.counts["ties"] += 1

    # -- the graph's estimate ------------------------------------------------------------------------

    def _settle(self) -> None:
        if self.graph.update():
            self._changes.estimates = True
            for anchor in self.anchors.follow(self.graph.estimate):
                self._anchor_puts[anchor.anchor_id] = anchor
                self._changes.anchors.add(anchor.anchor_id)

    def placement_of(self, key: MapKey, with_uncertainty: bool = True):
        """(T_global_local, sigma m, sigma deg, via) of a map, placed by the graph or (before its first node) by its
        epoch link to a placed epoch; None if it is not placed."""
        placed = self.graph.placement(key, with_uncertainty)
        meta = self.meta.get(key)
        if placed is not None:
            return placed.T_global_local, placed.sigma_m, placed.sigma_deg, meta.via if meta else "match"
        state = self.graph.maps.get(key)
        if meta is None or meta.link is None or (state is not None and state.nodes):
            return None
        previous_epoch, T_prev_curr, sigma_m, sigma_deg = meta.link
        old = self.placement_of(MapKey(key.device, key.engine, previous_epoch), with_uncertainty)
        if old is None:
            return None
        return old[0] @ T_prev_curr, old[1] + sigma_m, old[2] + sigma_deg, "epoch_link"

    def alignments_due(self, now_s: float) -> list[AlignmentOut]:
        """The alignments to publish now: changed ones (a new version each), and every active map's at least every
        ``publish_interval_s``."""
        s = self.settings
        out = []
        for key, meta in self.meta.items():
            placement = self.placement_of(key, with_uncertainty=False)
            valid = placement is not None
            if not valid and meta.published is None:
                continue  # never placed: nothing to say yet
            T = placement[0] if valid else meta.published[0]
            changed = meta.published is None or meta.published[1] != valid
            if not changed and valid:
                moved_m, turned_deg = pose_difference(meta.published[0], T)
                changed = moved_m >= s.publish_min_change_m or turned_deg >= s.publish_min_change_deg
            active = meta.last_activity_s > meta.published_s
            if not (changed or (active and now_s - meta.published_s >= s.publish_interval_s)):
                continue
            if changed:
                meta.version += 1
                self._changes.maps.add(key)
            meta.published, meta.published_s = (np.array(T), valid), now_s
            out.append(self._alignment_out(key, meta))
        return out

    def current_alignments(self, device: str | None = None) -> list[AlignmentOut]:
        """What was last published of every map (of ``device``): a late joiner's query."""
        return [self._alignment_out(k, m) for k, m in self.meta.items()
                if m.published is not None and (device is None or k.device == device)]  # fmt: skip

    def _alignment_out(self, key: MapKey, meta: MapMeta) -> AlignmentOut:
        T, valid = meta.published
        placement = self.placement_of(key) if valid else None
        sigma_m, sigma_deg, via = (placement[1], placement[2], placement[3]) if placement is not None else (0, 0, "")
        constraints, residual = self._support(key)
        state = self.graph.maps.get(key)
        newest = self.graph.nodes[state.nodes[-1]].keyframe_id if state is not None and state.nodes else 0
        return AlignmentOut(key, valid, np.array(T), meta.version, sigma_m, sigma_deg, constraints, residual,
                            max(newest, 0), via)  # fmt: skip

    def _support(self, key: MapKey) -> tuple[int, float]:
        """Match edges touching the map, and the RMS of their residuals (m)."""
        state = self.graph.maps.get(key)
        if state is None:
            return 0, 0.0
        residuals = []
        for edge in self.graph.edges_touching(state.nodes, EdgeKind.MATCH):
            r = self.graph.edge_residual(edge)
            if r is not None:
                residuals.append(r[0])
        return len(residuals), float(np.sqrt(np.mean(np.square(residuals)))) if residuals else 0.0

    # -- anchors -------------------------------------------------------------------------------------

    def anchor_request(self, request: AnchorRequestIn, now_unix_ms: int) -> AnchorResult:
        """Host, resolve, update, delete or list anchors; an ``AnchorError``'s status becomes the result's."""
        try:
            anchors = self._anchor_op(request, now_unix_ms)
        except AnchorError as exc:
            self.counts[f"anchor_{request.op.lower()}_{exc.status.lower()}"] += 1
            return AnchorResult(exc.status, str(exc))
        self.counts[f"anchor_{request.op.lower()}_ok"] += 1
        return AnchorResult("OK", "ok", tuple(anchors))

    def _anchor_op(self, r: AnchorRequestIn, now_unix_ms: int) -> list[Anchor]:
        if r.op == "LIST":
            return self.anchors.all()
        if r.op == "RESOLVE":
            return [self.anchors.get(check_anchor_id(r.anchor_id))]
        if r.op == "DELETE":
            gone = self.anchors.delete(check_anchor_id(r.anchor_id), r.if_match)
            self._removed_anchor(gone.anchor_id, "deleted")
            return [gone]
        if r.op == "HOST":
            node_id, T_node_anchor, T_global_anchor = self._place_anchor(r)
            anchor = self.anchors.host(r.anchor_id, node_id, T_node_anchor, T_global_anchor, r.device, now_unix_ms,
                                       r.ttl_s, r.payload or b"", r.attributes)  # fmt: skip
        elif r.op == "UPDATE":
            check_anchor_id(r.anchor_id)
            self.anchors.get(r.anchor_id)
            place = self._place_anchor(r) if (r.T_cam_anchor is not None or r.T_global_anchor is not None) else None
            anchor = self.anchors.update(r.anchor_id, now_unix_ms, r.if_match, place, r.payload, r.ttl_s,
                                         r.attributes, r.replace_attributes)  # fmt: skip
        else:
            raise AnchorError("INVALID", f"unknown anchor operation {r.op!r}")
        self._anchor_puts[anchor.anchor_id] = anchor
        self._anchor_deletes.pop(anchor.anchor_id, None)
        self._changes.anchors.add(anchor.anchor_id)
        return [anchor]

    def _place_anchor(self, r: AnchorRequestIn) -> tuple[int, np.ndarray, np.ndarray]:
        """(node, T_node_anchor, T_global_anchor) of a pose given relative to a device's camera at one of its frames,
        or in the space's frame (the admin API)."""
        if r.T_cam_anchor is not None:
            T_cam_anchor = check_pose(r.T_cam_anchor, "T_cam_anchor")
            poses = self.poses.get(r.device)
            at = poses.at(r.frame_seq) if poses is not None else {}
            if not at:
                raise AnchorError("NOT_PLACED", f"no pose of {r.device}'s frame {r.frame_seq} is held (it is older "
                                                "than the last few seconds, or not yet posed)")  # fmt: skip
            T_body_cam = self.T_body_cam.get(r.device, np.eye(4))
            choices = []
            for key, record in at.items():
                placed = self.graph.placement(key)
                state = self.graph.maps.get(key)
                if placed is None or not record.metric or state is None:
                    continue
                choices.append((placed.sigma_m, key, record.T_local_body @ T_body_cam))
            if not choices:
                raise AnchorError("NOT_PLACED", f"{r.device} is not placed in the space's frame at frame "
                                                f"{r.frame_seq} (not aligned yet)")  # fmt: skip
            _, key, T_local_cam = min(choices, key=lambda c: c[0])
            T_local_anchor = T_local_cam @ T_cam_anchor
            # on the node nearest the camera that placed it, not the anchor: the engine's pose between the two is
            # then the shortest, and that node's placement the host's own at the time (a map's early nodes bend)
            nodes = self.graph.maps[key].nodes
            node_id = min(nodes, key=lambda n: np.linalg.norm(self.graph.nodes[n].T_local_cam[:3, 3]
                                                              - T_local_cam[:3, 3]))  # fmt: skip
            T_node_anchor = invert_transform(self.graph.nodes[node_id].T_local_cam) @ T_local_anchor
            return node_id, T_node_anchor, self.graph.estimate(node_id) @ T_node_anchor
        if r.T_global_anchor is not None:
            T_global_anchor = check_pose(r.T_global_anchor, "T_global_anchor")
            found = self.nearest_placed_node(T_global_anchor)
            if found is None:
                raise AnchorError("NOT_PLACED", "the space has no frame yet (no device is placed in it)")
            node_id, T_global_node = found
            return node_id, invert_transform(T_global_node) @ T_global_anchor, T_global_anchor
        raise AnchorError("INVALID", "a pose is needed: T_cam_anchor with frame_seq, or T_global_anchor")

    def nearest_placed_node(self, T_global: np.ndarray) -> tuple[int, np.ndarray] | None:
        best = None
        for node_id, T in self.graph.estimates().items():
            d = float(np.linalg.norm(T[:3, 3] - T_global[:3, 3]))
            if best is None or d < best[0]:
                best = (d, node_id, T)
        return None if best is None else (best[1], best[2])

    def expire_anchors(self, now_unix_ms: int) -> None:
        for anchor in self.anchors.expire(now_unix_ms):
            self._removed_anchor(anchor.anchor_id, "expired")

    def _removed_anchor(self, anchor_id: str, reason: str) -> None:
        self._anchor_puts.pop(anchor_id, None)
        self._anchor_deletes[anchor_id] = reason
        self._changes.removed_anchors.add(anchor_id)
        self._changes.anchors.discard(anchor_id)

    def take_anchor_changes(self) -> tuple[list[Anchor], dict[str, str]]:
        """(anchors to publish, {anchor id: "deleted" | "expired"} to remove) since the last call."""
        puts, deletes = list(self._anchor_puts.values()), dict(self._anchor_deletes)
        self._anchor_puts, self._anchor_deletes = {}, {}
        return puts, deletes

    # -- devices -------------------------------------------------------------------------------------

    def forget_device(self, device: str) -> tuple[int, int, list[MapKey]]:
        """Remove a device's keyframes, nodes and constraints and optimise again; (keyframes removed, constraints
        removed, other devices' maps no longer placed). Its anchors, and those on maps no longer placed, stay where
        they are, moved to the nearest node still placed."""
        nodes_before = {n for n, node in self.graph.nodes.items() if node.map_key.device == device}
        matches_gone = sum(1 for e in self.graph.edges.values() if e.kind is not EdgeKind.ODOMETRY
                           and (e.a in nodes_before or e.b in nodes_before))  # fmt: skip
        for node_id in nodes_before:
            self.retrieval.remove(node_id)
        keyframes = self.store.remove_device(device)
        _, _, floating = self.graph.remove_device(device)
        lost = nodes_before | {n for n, node in self.graph.nodes.items() if not self.graph.placed(n)}
        for anchor in self.anchors.reattach(lost, self.nearest_placed_node):
            self._anchor_puts[anchor.anchor_id] = anchor
            self._changes.anchors.add(anchor.anchor_id)
        for key in [k for k in self.meta if k.device == device]:
            del self.meta[key]
        for table in (self.node_of,):
            for k in [k for k in table if k[0].device == device]:
                del table[k]
        self.poses.pop(device, None)
        self.T_body_cam.pop(device, None)
        self._views = {k: v for k, v in self._views.items() if k.device != device}
        self.evidence = {k: [e for e in v if e.kind_args[0] not in nodes_before and e.kind_args[1] not in nodes_before]
                         for k, v in self.evidence.items() if all(m.device != device for m in k)}  # fmt: skip
        self.constraints = [c for c in self.constraints if c.map_a.device != device and c.map_b.device != device]
        self._changes.removed_devices.add(device)
        self._changes.estimates = True
        self._settle()
        return keyframes, matches_gone, floating

    # -- state ---------------------------------------------------------------------------------------

    def restored(self, last_constraint_id: int) -> None:
        """After ``persist.load`` filled this space: anchors follow the graph's new estimate, nothing is pending."""
        self._next_constraint = last_constraint_id + 1
        self._views = {}
        for (key, keyframe_id), node_id in self.node_of.items():
            if self.store.get(key, keyframe_id) is not None and node_id in self.graph.nodes:
                cell = self._cell(self.graph.nodes[node_id].T_local_cam)
                self._views.setdefault(key, {}).setdefault(cell, []).append(node_id)
        self._retired = max((k.map_epoch - RETIRED_EPOCH_BASE + 1 for k in self.graph.maps
                             if k.map_epoch >= RETIRED_EPOCH_BASE), default=0)  # fmt: skip
        self.anchors.follow(self.graph.estimate)
        for anchor in self.anchors.all():  # published again, moved or not: the bus keeps no history
            self._anchor_puts[anchor.anchor_id] = anchor
        self.graph.take_new_edges()
        self._changes = Changes(anchors={a.anchor_id for a in self.anchors.all()})

    def status(self) -> dict:
        """Counts of what the space holds (for the admin API and metrics)."""
        placed = [k for k, m in self.graph.maps.items() if m.placed]
        return {
            "frame_fixed": self.graph.frame_node is not None,
            "frame_device": self.graph.nodes[self.graph.frame_node].map_key.device
            if self.graph.frame_node is not None else "",
            "keyframes": self.store.summary().keyframes,
            "nodes": len(self.graph.nodes),
            "landmarks": sum(len(kf.landmark_positions_local_m) for k in self.store.maps()
                             for kf in self.store.keyframes(k)),
            "constraints": sum(1 for e in self.graph.edges.values() if e.kind is EdgeKind.MATCH),
            "anchors": len(self.anchors),
            "maps_placed": len(placed),
        }  # fmt: skip

    def take_changes(self) -> Changes:
        self._changes.edges.update(e for e in self.graph.take_new_edges() if e in self.graph.edges)
        out, self._changes = self._changes, Changes()
        return out
