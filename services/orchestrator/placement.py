"""Where a device's pipeline runs: the edge or a cloud cluster, chosen by its latency budget, room and space.

Pure: clusters come from a parsed document, the usage of each from a ``Ledger`` the caller keeps, reachability
from a set the caller measures; ``place`` reads them and decides, ``Ledger.allocate`` records what it chose.

Policy (issue 23): a cluster is eligible when it is reachable, has room (CPU, memory, device count) and its
``rtt_ms`` plus the device's processing time fits the device's budget. Room is the configured capacity, or less
where the caller read less on the cluster's schedulable nodes (``room``: their allocatable less what other
workloads request there), and one of those nodes must hold the device's pod alone, and have room for it beside
arcoord's pods on it now (where the caller says what they take, ``NodeRoom.less``): what the nodes hold can grow
back, so a device refused by them is asked to come again, where one bigger than the configured capacity is not.

Among the eligible, in this order:

1. a cluster already holding the space (its global map first, then the one with most of its devices), so that
   the devices of a space and their global map stay together where the budget allows;
2. a cloud cluster, when one is eligible: the edge is small and kept for the devices only it can serve in time;
3. an edge cluster.

Within a rank the cluster with most free CPU wins (it spreads load), then the name (decisions are reproducible).
A decision costs one pass over the clusters and a look-up of the space, never a pass over devices.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Container, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace

import yaml

from arcoord.common.errors import OrchestratorError


class PlacementError(OrchestratorError):
    """A cluster document, a demand or an allocation that placement cannot accept (named in the message)."""


class Kind(str, enum.Enum):
    EDGE = "edge"
    CLOUD = "cloud"


# Milliseconds of processing per frame on a cluster's node: each engine alone, and the decoder and selector
# together. Engines run side by side (one container each), so a device's time is the slowest of its engines plus
# the decoder and selector. Round figures near DESIGN.md's performance budget; a deployment passes its own.
DEFAULT_PROCESSING_MS: Mapping[str, float] = {
    "decoder+selector": 5.0,
    "vio": 10.0,
    "direct": 15.0,
    "orbslam3-mono": 25.0,
    "orbslam3-mono-inertial": 25.0,
}
PIPELINE = "decoder+selector"  # the key of DEFAULT_PROCESSING_MS that every device pays

RETRY_AFTER_S = 30.0  # when a cluster that could serve the device is full or unreachable: room comes back

# A cluster's name goes into Kubernetes labels and log lines: a DNS-1123 label keeps it valid in both.
_NAME = re.compile(r"[a-z0-9]([-a-z0-9]{0,61}[a-z0-9])?")


@dataclass(frozen=True)
class Capacity:
    """CPU in millicores and memory in MiB (the pods' requests they can hold); ``max_devices`` None: no cap."""

    cpu_m: int
    memory_mib: int
    max_devices: int | None = None


@dataclass(frozen=True)
class Cluster:
    """A Kubernetes cluster devices can be placed on. The connection fields are the backend's, opaque here."""

    name: str
    kind: Kind
    capacity: Capacity
    rtt_ms: float  # measured round trip from the gateway
    api_url: str = ""
    token_file: str = ""
    ca_file: str = ""
    namespace: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not _NAME.fullmatch(self.name):
            raise PlacementError(
                f"cluster name {self.name!r} must be 1-63 lower-case letters, digits or '-', starting and ending "
                "with a letter or digit"
            )
        where = f"cluster {self.name!r}"
        try:
            object.__setattr__(self, "kind", Kind(self.kind))
        except ValueError:
            raise PlacementError(f"{where}: kind must be 'edge' or 'cloud', not {self.kind!r}") from None
        capacity = self.capacity
        if not isinstance(capacity, Capacity):
            raise PlacementError(f"{where}: capacity must have cpu_m and memory_mib (and may have max_devices)")
        for name, unit in (("cpu_m", "millicores"), ("memory_mib", "MiB")):
            value = getattr(capacity, name)
            if not _whole(value) or value <= 0:
                raise PlacementError(f"{where}: capacity.{name} must be a positive whole number of {unit}, "
                                     f"not {value!r}")  # fmt: skip
        if capacity.max_devices is not None and (not _whole(capacity.max_devices) or capacity.max_devices <= 0):
            raise PlacementError(f"{where}: capacity.max_devices must be a positive whole number or absent, "
                                 f"not {capacity.max_devices!r}")  # fmt: skip
        if not _number(self.rtt_ms) or self.rtt_ms < 0:
            raise PlacementError(f"{where}: rtt_ms must be a number of milliseconds >= 0, not {self.rtt_ms!r}")
        for name in ("api_url", "token_file", "ca_file", "namespace"):
            if not isinstance(getattr(self, name), str):
                raise PlacementError(f"{where}: {name} must be a string, not {getattr(self, name)!r}")


def _whole(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


_CLUSTER_FIELDS = tuple(f.name for f in fields(Cluster))
_CAPACITY_FIELDS = tuple(f.name for f in fields(Capacity))


def parse_clusters(doc) -> list[Cluster]:
    """The clusters of a YAML or JSON document (text, or already loaded): a list of mappings, or one under
    ``clusters``. Each mapping has the fields of ``Cluster``, its capacity a mapping of those of ``Capacity``::

        clusters:
          - {name: edge-a, kind: edge, rtt_ms: 4, capacity: {cpu_m: 32000, memory_mib: 65536, max_devices: 20}}
          - {name: cloud-1, kind: cloud, rtt_ms: 35, capacity: {cpu_m: 512000, memory_mib: 2097152}}
    """
    if isinstance(doc, (str, bytes)):
        try:
            doc = yaml.safe_load(doc)
        except yaml.YAMLError as exc:
            raise PlacementError(f"the cluster document is not valid YAML or JSON: {exc}") from None
    if isinstance(doc, Mapping):
        if set(doc) != {"clusters"}:
            raise PlacementError(f"the cluster document must have only 'clusters', not {', '.join(map(str, doc))}")
        doc = doc["clusters"]
    if not isinstance(doc, list) or not doc:
        raise PlacementError("the cluster document must list at least one cluster (a list, or one under 'clusters')")
    clusters: list[Cluster] = []
    seen: dict[str, int] = {}
    for index, entry in enumerate(doc):
        where = f"clusters[{index}]"
        if not isinstance(entry, Mapping):
            raise PlacementError(f"{where} must be a mapping with {', '.join(_CLUSTER_FIELDS)}, not {entry!r}")
        name = entry.get("name")
        if name is not None:
            where = f"{where} ({name})"
        missing = [k for k in ("name", "kind", "capacity", "rtt_ms") if k not in entry]
        if missing:
            raise PlacementError(f"{where}: {', '.join(missing)} missing")
        unknown = [str(k) for k in entry if k not in _CLUSTER_FIELDS]
        if unknown:
            raise PlacementError(f"{where}: unknown field {', '.join(unknown)} (known: {', '.join(_CLUSTER_FIELDS)})")
        capacity = entry["capacity"]
        if not isinstance(capacity, Mapping):
            raise PlacementError(f"{where}: capacity must be a mapping of cpu_m, memory_mib and maybe max_devices")
        missing = [k for k in ("cpu_m", "memory_mib") if k not in capacity]
        unknown = [str(k) for k in capacity if k not in _CAPACITY_FIELDS]
        if missing:
            raise PlacementError(f"{where}: capacity.{', capacity.'.join(missing)} missing")
        if unknown:
            raise PlacementError(f"{where}: unknown capacity field {', '.join(unknown)} "
                                 f"(known: {', '.join(_CAPACITY_FIELDS)})")  # fmt: skip
        cluster = Cluster(**{**entry, "capacity": Capacity(**capacity)})
        if cluster.name in seen:
            raise PlacementError(f"{where}: the name {cluster.name!r} is taken by clusters[{seen[cluster.name]}]")
        seen[cluster.name] = index
        clusters.append(cluster)
    return clusters


@dataclass(frozen=True)
class Demand:
    """What one device's pod needs: the requests of its containers, summed, and the time its frames take."""

    space: str
    cpu_m: int
    memory_mib: int
    latency_budget_ms: float  # end to end: a cluster's rtt_ms plus processing_ms must fit in it
    processing_ms: float
    engines: tuple[str, ...] = ()


# Containers a pipeline pod may hold beside its services, counted when its template has them: the device's own
# bus router (an authenticated bus).
BESIDE_SERVICES = ("router",)


def demand_of(
    space: str,
    engines: Sequence[str],
    budget_ms: float,
    resources: Mapping[str, tuple[int, int]],
    processing_ms: Mapping[str, float] = DEFAULT_PROCESSING_MS,
) -> Demand:
    """The demand of a device of ``space`` running ``engines`` (registry presets, as ``engines_of`` gives them).

    ``resources``: (cpu_m, memory_mib) requested by each container, keyed "decoder", "selector", "engine:<preset>"
    (the pipeline pod's containers). ``processing_ms``: per engine, and for ``PIPELINE``.
    """
    if not _number(budget_ms) or budget_ms <= 0:
        raise PlacementError(f"the latency budget must be a positive number of milliseconds, not {budget_ms!r}")
    engines = tuple(engines)
    containers = ["decoder", *(f"engine:{e}" for e in engines), "selector"]
    containers += [c for c in BESIDE_SERVICES if c in resources]
    missing = [c for c in containers if c not in resources]
    if missing:
        raise PlacementError(f"no resource requests for {', '.join(missing)} (known: {', '.join(resources)})")
    untimed = [e for e in (PIPELINE, *engines) if e not in processing_ms]
    if untimed:
        raise PlacementError(f"no processing time for {', '.join(untimed)} (known: {', '.join(processing_ms)})")
    cpu_m = sum(resources[c][0] for c in containers)
    memory_mib = sum(resources[c][1] for c in containers)
    slowest_ms = max((processing_ms[e] for e in engines), default=0.0)
    return Demand(space, cpu_m, memory_mib, float(budget_ms), processing_ms[PIPELINE] + slowest_ms, engines)


@dataclass(slots=True)
class Usage:
    """What a cluster's placed devices request, summed."""

    cpu_m: int = 0
    memory_mib: int = 0
    devices: int = 0


class Ledger:
    """The capacity each cluster has given out, and where each space's devices and global map are.

    Keyed by cluster name, so clusters may be re-read (a new rtt, a new capacity) without losing the accounting.
    Not thread-safe: the caller serialises ``place`` and ``allocate`` of one decision under its own lock.
    """

    def __init__(self):
        self._usage: dict[str, Usage] = {}
        self._devices: dict[Hashable, tuple[str, Demand]] = {}
        self._spaces: dict[str, dict[str, int]] = {}  # space -> cluster -> devices of it there
        self._globalmaps: dict[str, str] = {}  # space -> cluster of its global map
        self._map_demands: dict[str, Demand] = {}  # space -> what its global map requests (held on its cluster)

    def usage(self, cluster: str) -> Usage:
        used = self._usage.get(cluster)
        return Usage(used.cpu_m, used.memory_mib, used.devices) if used else Usage()

    def free(self, cluster: Cluster, capacity: Capacity | None = None) -> Capacity:
        """Room left of ``capacity`` (None: the cluster's); negative when less is there than is given out."""
        used = self._usage.get(cluster.name) or Usage()
        cap = capacity or cluster.capacity
        devices = None if cap.max_devices is None else cap.max_devices - used.devices
        return Capacity(cap.cpu_m - used.cpu_m, cap.memory_mib - used.memory_mib, devices)

    def fits(self, demand: Demand, cluster: Cluster, capacity: Capacity | None = None) -> bool:
        """Whether ``demand`` fits in what ``capacity`` (None: the cluster's) leaves."""
        cap = capacity or cluster.capacity
        used = self._usage.get(cluster.name)
        if used is None:
            return _fits_empty(demand, cap)
        return (
            used.cpu_m + demand.cpu_m <= cap.cpu_m
            and used.memory_mib + demand.memory_mib <= cap.memory_mib
            and (cap.max_devices is None or used.devices < cap.max_devices)
        )

    def allocate(self, device: Hashable, cluster: Cluster, demand: Demand) -> None:
        """Record ``device`` on ``cluster``; refused when it is recorded already or the cluster has no room."""
        if device in self._devices:
            raise PlacementError(f"{device} is placed already, on {self._devices[device][0]}: release it first")
        if not self.fits(demand, cluster):
            free = self.free(cluster)
            raise PlacementError(
                f"{device} does not fit on {cluster.name}: it needs {demand.cpu_m} m CPU and {demand.memory_mib} MiB, "
                f"{free.cpu_m} m and {free.memory_mib} MiB are free"
                + ("" if free.max_devices is None else f" and room for {free.max_devices} devices")
            )
        used = self._usage.setdefault(cluster.name, Usage())
        used.cpu_m += demand.cpu_m
        used.memory_mib += demand.memory_mib
        used.devices += 1
        self._devices[device] = (cluster.name, demand)
        held = self._spaces.setdefault(demand.space, {})
        held[cluster.name] = held.get(cluster.name, 0) + 1

    def release(self, device: Hashable) -> str:
        """Forget ``device``; returns the cluster it was on."""
        try:
            cluster, demand = self._devices.pop(device)
        except KeyError:
            raise PlacementError(f"{device} is not placed") from None
        used = self._usage[cluster]
        used.cpu_m -= demand.cpu_m
        used.memory_mib -= demand.memory_mib
        used.devices -= 1
        held = self._spaces[demand.space]
        held[cluster] -= 1
        if not held[cluster]:
            del held[cluster]
            if not held:
                del self._spaces[demand.space]
        return cluster

    def cluster_of(self, device: Hashable) -> str | None:
        placed = self._devices.get(device)
        return placed[0] if placed else None

    def clusters_of(self, space: str) -> dict[str, int]:
        """The clusters holding devices of ``space``, with how many each holds."""
        return dict(self._spaces.get(space, {}))

    def set_globalmap(self, space: str, cluster: str | None, demand: Demand | None = None) -> None:
        """Record where the global map of ``space`` runs (None: nowhere, it was deleted), holding ``demand`` (its pod's
        requests; no device of the cluster's count) on that cluster until it moves or is deleted. Never refused: a
        map the cluster already runs is counted even where it no longer fits (``free`` goes negative)."""
        before, held = self._globalmaps.pop(space, None), self._map_demands.pop(space, None)
        if before is not None and held is not None:
            used = self._usage[before]
            used.cpu_m -= held.cpu_m
            used.memory_mib -= held.memory_mib
        if cluster is None:
            return
        self._globalmaps[space] = cluster
        if demand is not None:
            used = self._usage.setdefault(cluster, Usage())
            used.cpu_m += demand.cpu_m
            used.memory_mib += demand.memory_mib
            self._map_demands[space] = demand

    def globalmap_of(self, space: str) -> str | None:
        return self._globalmaps.get(space)

    def globalmaps_on(self, cluster: str) -> int:
        """How many global maps run on ``cluster``."""
        return sum(1 for held in self._globalmaps.values() if held == cluster)

    def homes(self, space: str) -> list[str]:
        """The clusters holding ``space``, most preferred first: its global map's, then by devices held."""
        held = self._spaces.get(space, {})
        home = self._globalmaps.get(space)
        ranked = sorted(held, key=lambda c: (-held[c], c))
        return [home, *(c for c in ranked if c != home)] if home is not None else ranked


def _fits_empty(demand: Demand, cap: Capacity) -> bool:
    return demand.cpu_m <= cap.cpu_m and demand.memory_mib <= cap.memory_mib


@dataclass(frozen=True)
class NodeLoad:
    """One schedulable node: its allocatable, and what other workloads' pods bound to it request (CPU millicores,
    memory MiB). arcoord's own pods are not in it: the ledger counts them."""

    cpu_m: int
    memory_mib: int
    other_cpu_m: int = 0
    other_memory_mib: int = 0
    name: str = ""


def _frontier(sizes: Iterable[tuple[int, int]]) -> tuple[tuple[int, int], ...]:
    """The (cpu_m, memory_mib) no other of ``sizes`` exceeds in both, by CPU: a thousand nodes of a few shapes stay
    a few sizes to look through."""
    kept: list[tuple[int, int]] = []
    for cpu_m, memory_mib in sorted(set(sizes), reverse=True):
        if not kept or memory_mib > kept[-1][1]:
            kept.append((cpu_m, memory_mib))
    return tuple(kept)


@dataclass(frozen=True)
class NodeRoom:
    """What a cluster's schedulable nodes hold for arcoord, in all and per node (a pod goes on one node): their
    allocatable less what other workloads' pods request on them; and, once ``less`` is told what arcoord's own
    pods take of each node, what each has left now."""

    total: Capacity
    count: int
    sizes: tuple[tuple[int, int], ...]  # each node's room without arcoord's pods (its frontier, by CPU)
    others: Capacity = Capacity(0, 0)  # what other workloads' pods request on these nodes
    nodes: tuple[tuple[str, int, int], ...] = ()  # (name, cpu_m, memory_mib) of each, without arcoord's pods
    now: tuple[tuple[int, int], ...] | None = None  # each node's room left beside arcoord's pods; None: not told

    @classmethod
    def of(cls, nodes: Iterable[NodeLoad | tuple[int, int]]) -> NodeRoom:
        loads = [n if isinstance(n, NodeLoad) else NodeLoad(*n) for n in nodes]
        room = tuple((n.name, n.cpu_m - n.other_cpu_m, n.memory_mib - n.other_memory_mib) for n in loads)
        total = Capacity(sum(cpu_m for _, cpu_m, _ in room), sum(memory_mib for _, _, memory_mib in room))
        others = Capacity(sum(n.other_cpu_m for n in loads), sum(n.other_memory_mib for n in loads))
        return cls(total, len(loads), _frontier((cpu_m, memory_mib) for _, cpu_m, memory_mib in room), others, room)

    def less(self, taken: Mapping[str, tuple[int, int]]) -> NodeRoom:
        """This room with what arcoord's pods take of each node (by node name: cpu_m, memory_mib) taken off."""
        left = ((cpu_m - taken.get(name, (0, 0))[0], memory_mib - taken.get(name, (0, 0))[1])
                for name, cpu_m, memory_mib in self.nodes)  # fmt: skip
        return replace(self, now=_frontier(left))

    def holds(self, demand: Demand) -> bool:
        """Whether one of the nodes, empty of arcoord's pods, could take ``demand``'s pod."""
        return _any_fits(self.sizes, demand)

    def has_room(self, demand: Demand) -> bool:
        """Whether one of the nodes has room for ``demand``'s pod beside arcoord's pods on it now (True: not told)."""
        return self.now is None or _any_fits(self.now, demand)


def _any_fits(sizes: Iterable[tuple[int, int]], demand: Demand) -> bool:
    return any(cpu_m >= demand.cpu_m and memory_mib >= demand.memory_mib for cpu_m, memory_mib in sizes)


def within(configured: Capacity, room: Capacity | None) -> Capacity:
    """The configured capacity, cut down to ``room`` (what the cluster's nodes hold; None: not known)."""
    if room is None:
        return configured
    return Capacity(min(configured.cpu_m, room.cpu_m), min(configured.memory_mib, room.memory_mib),
                    configured.max_devices)  # fmt: skip


@dataclass(frozen=True)
class Decision:
    """Where a device goes (``cluster``) and why; on a refusal (``cluster`` None) why each cluster could not take
    it (``refusals``) and when to ask again (``retry_after_s``; None: no cluster can ever meet the demand)."""

    cluster: str | None
    reason: str
    retry_after_s: float | None = None
    refusals: Mapping[str, str] = field(default_factory=dict)


# Why a cluster is not eligible; the first four may pass, the last two do not while the clusters stay as they are.
_FULL, _UNREACHABLE, _NO_NODE, _NO_ROOM = "full", "unreachable", "no node", "no room"
_BUDGET, _TOO_SMALL = "budget", "too small"


def place(
    demand: Demand,
    clusters: Sequence[Cluster],
    ledger: Ledger,
    reachable: Container[str] | None = None,
    retry_after_s: float = RETRY_AFTER_S,
    room: Mapping[str, NodeRoom] | None = None,
) -> Decision:
    """The cluster for ``demand`` by the module's policy; nothing is recorded (``Ledger.allocate`` does that).

    ``reachable``: the names of the clusters that answer now (None: all of them). ``room``: by cluster name, what
    its schedulable nodes hold (a cluster missing from it: its configured capacity only).
    """
    room = room or {}
    eligible: dict[str, Cluster] = {}
    best: dict[Kind, tuple[int, str]] = {}  # kind -> (-free cpu_m, name) of its best eligible cluster
    not_eligible: dict[str, str] = {}
    usage = ledger._usage
    for cluster in clusters:
        name = cluster.name
        if cluster.rtt_ms + demand.processing_ms > demand.latency_budget_ms:
            not_eligible[name] = _BUDGET
            continue
        if reachable is not None and name not in reachable:
            not_eligible[name] = _UNREACHABLE
            continue
        nodes = room.get(name)
        capacity = within(cluster.capacity, None if nodes is None else nodes.total)
        if nodes is not None and not nodes.holds(demand) and _fits_empty(demand, cluster.capacity):
            not_eligible[name] = _NO_NODE
            continue
        if not ledger.fits(demand, cluster, capacity):
            not_eligible[name] = _FULL if _fits_empty(demand, cluster.capacity) else _TOO_SMALL
            continue
        if nodes is not None and not nodes.has_room(demand):
            not_eligible[name] = _NO_ROOM
            continue
        eligible[name] = cluster
        used = usage.get(name)
        rank = ((used.cpu_m if used else 0) - capacity.cpu_m, name)
        if cluster.kind not in best or rank < best[cluster.kind]:
            best[cluster.kind] = rank
    if eligible:
        for home in ledger.homes(demand.space):
            if home in eligible:
                held = ledger.clusters_of(demand.space).get(home, 0)
                why = f"{held} of its devices" if held else ""
                if home == ledger.globalmap_of(demand.space):
                    why = f"its global map and {why}" if held else "its global map"
                return Decision(home, f"{home} ({eligible[home].kind.value}): keeps space {demand.space} with {why}")
        if Kind.CLOUD in best:
            name = best[Kind.CLOUD][1]
            why = (f"meets the {demand.latency_budget_ms:g} ms budget with {eligible[name].rtt_ms:g} ms rtt + "
                   f"{demand.processing_ms:g} ms processing")  # fmt: skip
            return Decision(name, f"{name} (cloud): {why}")
        name = best[Kind.EDGE][1]
        why = f"no cloud cluster can take it now within the {demand.latency_budget_ms:g} ms budget (rtt, room or reach)"
        return Decision(name, f"{name} (edge): {why}")
    return _refusal(demand, clusters, ledger, not_eligible, retry_after_s, room)


def _refusal(demand: Demand, clusters: Sequence[Cluster], ledger: Ledger, not_eligible: dict[str, str],
             retry_after_s: float, room: Mapping[str, NodeRoom]) -> Decision:  # fmt: skip
    refusals: dict[str, str] = {}
    for cluster in clusters:
        why = not_eligible[cluster.name]
        if why == _BUDGET:
            refusals[cluster.name] = (f"budget: {cluster.rtt_ms:g} ms rtt + {demand.processing_ms:g} ms processing > "
                                      f"{demand.latency_budget_ms:g} ms")  # fmt: skip
        elif why in (_FULL, _TOO_SMALL):
            nodes = room.get(cluster.name)
            total = None if nodes is None else nodes.total
            free = ledger.free(cluster, within(cluster.capacity, total)) if why == _FULL else cluster.capacity
            devices = "" if free.max_devices is None else f", room for {max(free.max_devices, 0)} devices"
            held = "" if total is None else f" (its schedulable nodes hold {total.cpu_m} m, {total.memory_mib} MiB"
            if nodes is not None and (nodes.others.cpu_m or nodes.others.memory_mib):
                held += f" beside other workloads' {nodes.others.cpu_m} m, {nodes.others.memory_mib} MiB"
            held += ")" if held else ""
            refusals[cluster.name] = (f"full: {free.cpu_m} m CPU, {free.memory_mib} MiB{devices} free{held}"
                                      if why == _FULL else
                                      f"too small: {free.cpu_m} m CPU, {free.memory_mib} MiB in all")  # fmt: skip
        elif why == _NO_NODE:
            nodes = room[cluster.name]
            largest = (f"the largest holds {nodes.sizes[0][0]} m, {nodes.sizes[0][1]} MiB" if nodes.sizes
                       else "it has none of its tier")  # fmt: skip
            if nodes.sizes and (nodes.others.cpu_m or nodes.others.memory_mib):
                largest += " beside other workloads"
            refusals[cluster.name] = f"no node: no schedulable node holds the pod alone ({largest})"
        elif why == _NO_ROOM:
            roomiest = room[cluster.name].now[0] if room[cluster.name].now else (0, 0)
            refusals[cluster.name] = (f"no room: no schedulable node has room for the pod beside arcoord's pods on "
                                      f"it (the roomiest has {roomiest[0]} m, {roomiest[1]} MiB left)")  # fmt: skip
        else:
            refusals[cluster.name] = why
    if not clusters:
        return Decision(None, "no cluster is configured", None, refusals)
    waiting = any(why in (_FULL, _UNREACHABLE, _NO_NODE, _NO_ROOM) for why in not_eligible.values())
    need = f"{demand.cpu_m} m CPU, {demand.memory_mib} MiB, {demand.processing_ms:g} ms processing"
    detail = "; ".join(f"{name}: {why}" for name, why in refusals.items())
    if waiting:
        return Decision(None, f"no cluster can take it now ({need}): {detail}", retry_after_s, refusals)
    return Decision(None, f"no cluster can ever take it as configured ({need}): {detail}", None, refusals)
