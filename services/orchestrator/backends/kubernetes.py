"""The kubernetes backend: each device's pipeline as one pod, each space's global map as one pod, on one or more
clusters, with the cluster as the source of truth.

Objects (``kubeobjects``): per device an owner ConfigMap holding its registration and session, and its pipeline
pod owned by it; per space an owner ConfigMap holding its quotas, its global map pod owned by it, and the map's
PersistentVolumeClaim. Deleting a device or space deletes its owner; the cluster's garbage collector removes the
pod. A restarted orchestrator (or a second one) rebuilds every device and space from the owners it finds, so
nothing is lost with it; ``close()`` leaves the cluster's objects alone.

A watcher lists the pods every ``watch_interval_s``: a device's or space's pod that failed is deleted and one
that is gone is created again, and the event is kept in the device's owner (shown in its status).

A device waits for its pod to be bound, running and ready (the kubelet runs the containers' gRPC readiness
probes), or is refused with the reason the cluster gives (unschedulable, a manifest the API server rejects) and
leaves nothing behind. With several clusters (``ARCOORD_KUBERNETES__CLUSTERS``) ``arcoord.orchestrator.placement``
chooses one per device.

Placement counts a cluster's room as the smaller of its configured capacity and what its nodes can hold: the
watcher reads the allocatable CPU and memory of the Ready, schedulable nodes a pod of its tier may go on (labels and
taints), less what other workloads' pods bound to them request; their sum bounds the cluster, and one of them
must hold the device's pod beside arcoord's pods on it, so a device is refused (and asked to come again) before a
pod is made that no node takes. Without the right to list nodes (a Role without the chart's ClusterRole) the
configured capacity alone counts, and without the right to list pods the nodes' allocatable alone; the log says
so once.

On an authenticated bus (``bus_pki_dir`` and ``bus_tenant_routers``, as the chart's ``bus.tls`` sets them) each
device's pod, and each space's global map pod, holds its tenant's own router, ruled for that tenant only
(``arcoord.common.busacl``), as the local backend's tenant routers are: the backend issues a certificate per
container of the pod from the bus's CA (common name: its role; names: loopback, for the pod's own links and
probes, and the pod's name, which the orchestrator's control calls check since the pod's address is not known
before it runs) and keeps them with the router's configuration in a Secret of the pod's name, owned by the same
owner (the garbage collector removes it with the pod). Each container mounts the CA's certificate and its own
certificate and key only.
"""

from __future__ import annotations

import functools
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from prometheus_client import Counter, Gauge

from arcoord.common import busacl
from arcoord.common.errors import OrchestratorError
from arcoord.orchestrator import placement
from arcoord.orchestrator.backends import kubeobjects as objects
from arcoord.orchestrator.backends.base import (
    Backend,
    CapacityError,
    ClusterView,
    DeviceExistsError,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    Placement,
    ServiceState,
    SessionRecord,
    SpaceExistsError,
    SpaceHandle,
    SpaceSpec,
    StartError,
    UnknownDeviceError,
    UnknownSpaceError,
    device_plan,
    space_plan,
)
from arcoord.orchestrator.backends.local import DEVICE_START_SECONDS, GLOBALMAP_START_SECONDS
from arcoord.orchestrator.backends.tenantbus import role_cn, tenant_acl
from arcoord.orchestrator.settings import KubernetesSettings, OrchestratorSettings

log = logging.getLogger(__name__)

PODS_RECREATED = Counter(
    "arcoord_orchestrator_pods_recreated_total", "Pipeline and global map pods created again after they failed or went",
    ["kind"],
)
PLACEMENTS = Counter("arcoord_orchestrator_placements_total", "Devices placed, by cluster kind (or refused)", ["kind"])
API_ERRORS = Counter("arcoord_orchestrator_kubernetes_errors_total", "Kubernetes API calls that failed", ["call"])
NODE_ROOM = Gauge("arcoord_orchestrator_cluster_node_room",
                  "What a cluster's Ready, schedulable nodes of its tier hold in all (allocatable)",
                  ["cluster", "resource"])  # fmt: skip
POLL_S = 0.1  # a starting pod's state read this often


def _read_yaml(path: Path | None, what: str, setting: str) -> dict | None:
    if path is None:
        return None
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise OrchestratorError(f"ARCOORD_KUBERNETES__{setting}: cannot read {what} {path}: {exc}") from None
    if not isinstance(doc, dict):
        raise OrchestratorError(f"ARCOORD_KUBERNETES__{setting}: {path} is not a YAML mapping ({what})")
    return doc


def api_client(url: str, token_file: Path, ca_file: Path):
    """A client of the API server at ``url``, authenticated by the bearer token in ``token_file`` (read again
    before each call: service account tokens are rotated) and checking its certificate against ``ca_file``."""
    from kubernetes import client

    def token() -> str:
        try:
            return Path(token_file).read_text().strip()
        except OSError as exc:
            raise OrchestratorError(f"cannot read the Kubernetes token {token_file}: {exc}") from None

    for path, what in ((token_file, "token"), (ca_file, "CA certificate")):
        if not Path(path).is_file():
            raise OrchestratorError(f"the Kubernetes API {url}: no {what} file {path}")
    conf = client.Configuration()
    conf.host = url
    conf.ssl_ca_cert = str(ca_file)
    conf.api_key = {"authorization": token()}
    conf.api_key_prefix = {"authorization": "Bearer"}
    conf.refresh_api_key_hook = lambda c: c.api_key.update(authorization=token())
    conf.retries = 1
    api = client.ApiClient(conf)
    api.user_agent = "arcoord-orchestrator"
    return api


class _Timed:
    """An API object whose every call gives up after ``timeout_s`` (the client waits forever by default: a cluster
    that stops answering would hang the call, and with it a registration or the watcher)."""

    def __init__(self, api, timeout_s: float):
        self._api = api
        self._timeout_s = timeout_s

    def __getattr__(self, name: str):
        call = getattr(self._api, name)
        return functools.partial(call, _request_timeout=self._timeout_s) if callable(call) else call


def in_cluster_url() -> str:
    import os

    host, port = os.environ.get("KUBERNETES_SERVICE_HOST", ""), os.environ.get("KUBERNETES_SERVICE_PORT", "443")
    if not host:
        raise OrchestratorError(
            "the kubernetes backend runs outside a cluster (KUBERNETES_SERVICE_HOST is unset): set "
            "ARCOORD_KUBERNETES__API_URL, _TOKEN_FILE and _CA_FILE"
        )
    return f"https://[{host}]:{port}" if ":" in host else f"https://{host}:{port}"


def failure(exc) -> str:
    """What the API server said when it refused a call, in one line."""
    try:
        body = json.loads(exc.body)
        return f"{exc.status} {body.get('reason', '')}: {body.get('message', '')}".strip()
    except (TypeError, ValueError, AttributeError):
        return f"{getattr(exc, 'status', '?')} {getattr(exc, 'reason', exc)}"


@dataclass
class Cluster:
    """One API server the backend places pods on, and what placement knows of it."""

    plan: placement.Cluster
    namespace: str
    api: object  # kubernetes.client.ApiClient
    timeout_s: float
    core: object = None  # kubernetes.client.CoreV1Api, each call with timeout_s

    def __post_init__(self):
        from kubernetes import client

        self.core = _Timed(client.CoreV1Api(self.api), self.timeout_s)

    @property
    def name(self) -> str:
        return self.plan.name

    @property
    def kind(self) -> str:
        return self.plan.kind.value


# One cluster of its own, with no clusters file: placement checks only the budget, its scheduler checks the room.
UNBOUNDED = placement.Capacity(cpu_m=1 << 40, memory_mib=1 << 40)


@dataclass
class _Device:
    spec: DeviceSpec
    session: SessionRecord | None
    cluster: str
    reason: str
    name: str  # of its owner and its pod
    owner: dict  # the stored owner ConfigMap (its uid owns the pod)
    demand: placement.Demand  # what its pod requests, as placement counted it
    events: list[str] = field(default_factory=list)
    started_at: float = field(default_factory=time.time)
    node: str = ""


@dataclass
class _Space:
    spec: SpaceSpec
    cluster: str
    name: str
    owner: dict
    claim: str | None
    demand: placement.Demand
    started_at: float = field(default_factory=time.time)
    node: str = ""


class KubernetesBackend(Backend):
    name = "kubernetes"

    def __init__(self, settings: OrchestratorSettings):
        self._settings = settings
        k: KubernetesSettings = settings.kubernetes
        self._k = k
        self.data_dir = settings.data_dir
        self._pod_template = _read_yaml(k.pod_template, "the pipeline pod template", "POD_TEMPLATE")
        if self._pod_template is None:
            raise OrchestratorError(
                "the kubernetes backend needs ARCOORD_KUBERNETES__POD_TEMPLATE (the chart's device-pod.yaml)"
            )
        self._map_template = _read_yaml(k.globalmap_template, "the global map pod template", "GLOBALMAP_TEMPLATE")
        self._claim_template = _read_yaml(k.globalmap_claim_template, "the global map's claim template",
                                          "GLOBALMAP_CLAIM_TEMPLATE")  # fmt: skip
        self._tiers = _read_yaml(k.tiers, "the tiers", "TIERS") or {}
        self._ca = self._bus_ca(settings)
        self._requests = objects.container_requests(self._pod_template)
        map_requests = objects.container_requests(self._map_template or {})
        if self._ca is None:  # a pod's router runs (and counts) on an authenticated bus only
            self._requests.pop(objects.ROUTER_CONTAINER, None)
            map_requests.pop(objects.ROUTER_CONTAINER, None)
        self._map_requests = tuple(sum(r[i] for r in map_requests.values()) for i in (0, 1))
        self._clusters = {c.name: c for c in self._connect()}
        self._ledger = placement.Ledger()
        self._reachable: set[str] = set()
        self._room: dict[str, placement.NodeRoom] = {}  # what each cluster's nodes hold, where they can be read
        self._on_nodes: dict[str, dict[str, str]] = {}  # cluster -> the node of each of its pods of ours, as read
        self._unlisted: set[tuple[str, str]] = set()  # (cluster, nodes | pods) it refused to list (logged once)
        self._devices: dict[DeviceId, _Device] = {}
        self._spaces: dict[str, _Space] = {}
        self._starting: set[DeviceId] = set()
        self._spaces_starting: set[str] = set()
        self._lock = threading.Lock()
        self._closed = threading.Event()
        for cluster in self._clusters.values():
            try:
                self._adopt(cluster)
            except OrchestratorError as exc:  # served again once it answers (the watcher adopts it then)
                log.error("%s", exc)
        self._watcher = threading.Thread(target=self._watch, name="arcoord-kube-watcher", daemon=True)
        self._watcher.start()
        log.info(
            "kubernetes backend: clusters %s; %d devices and %d spaces found in them",
            ", ".join(f"{c.name} ({c.kind}, namespace {c.namespace})" for c in self._clusters.values()),
            len(self._devices), len(self._spaces),
        )  # fmt: skip

    @staticmethod
    def _bus_ca(settings: OrchestratorSettings):
        """The bus CA the pods' certificates are issued from (None: a plain bus)."""
        if not settings.bus.tls:
            return None
        if settings.bus_pki_dir is None or not settings.bus_tenant_routers:
            # on the shared router alone, whose rules know roles and not devices, no pod could join the bus
            raise OrchestratorError("on a bus with certificates the kubernetes backend gives every pod a router of its "
                                    "own: set ARCOORD_BUS_PKI_DIR and ARCOORD_BUS_TENANT_ROUTERS=true (the chart's "
                                    "bus.tls does)")  # fmt: skip
        from arcoord.common.buspki import BusCA  # only a TLS bus needs cryptography

        return BusCA.load(settings.bus_pki_dir)

    def _bus_files(self, pod: dict, space: str, device: str) -> dict[str, bytes]:
        """The tenant bus Secret's files of ``pod``: a certificate and key per container, the router's configuration."""
        from arcoord.common.buspki import LOOPBACK_HOSTS
        from arcoord.common.busrouter import router_config
        from arcoord.common.settings import BusSettings

        name = pod["metadata"]["name"]
        containers = objects.bus_containers(pod)
        services = [service for service in containers.values() if service != objects.ROUTER_CONTAINER]
        files = {objects.CA_CERT: self._ca.cert_pem}
        for container, service in containers.items():
            cn = (busacl.PIPELINE_ROUTER if device else busacl.SPACE_ROUTER) if service == objects.ROUTER_CONTAINER \
                else role_cn(space, device, service)  # fmt: skip
            files[f"{container}.pem"], files[f"{container}.key"] = self._ca.issue_pem(cn, (*LOOPBACK_HOSTS, name))
        listen, upstream = objects.router_endpoints(pod)
        files_in_pod = {"ca": objects.CA_CERT, "cert": objects.SERVICE_CERT, "key": objects.SERVICE_KEY}
        paths = {f"tls_{what}": f"{objects.BUS_MOUNT}/{file}" for what, file in files_in_pod.items()}
        # the pod's paths, not this process's: not checked for files here
        bus = BusSettings.model_construct(mode="router", listen=listen, connect=upstream, **paths)
        config = router_config(bus, tenant_acl(space, device, services))
        files[objects.ROUTER_CONFIG_KEY] = json.dumps(config, indent=2).encode()
        return files

    def _with_bus(self, cluster: Cluster, pod: dict, owner: dict, space: str, device: str = "") -> dict:
        """``pod`` on the bus: on an authenticated one, with its tenant's Secret (created here unless it is there)."""
        from kubernetes.client import ApiException

        if self._ca is None:
            return objects.tenant_bus(pod, None)
        objects.tenant_bus(pod, pod["metadata"]["name"])
        secret = objects.bus_secret(owner, self._bus_files(pod, space, device))
        try:
            cluster.core.create_namespaced_secret(cluster.namespace, secret)
        except ApiException as exc:
            if exc.status != 409:  # 409: a pod created again finds its owner's Secret
                API_ERRORS.labels("create_secret").inc()
                raise StartError(f"{space}/{device or 'globalmap'}: cluster {cluster.name} refused its bus Secret: "
                                 f"{failure(exc)}") from None  # fmt: skip
        return pod

    def _connect(self) -> list[Cluster]:
        k = self._k
        if k.clusters is None:
            url = k.api_url or in_cluster_url()
            token = k.token_file or k.service_account_dir / "token"
            ca = k.ca_file or k.service_account_dir / "ca.crt"
            plan = placement.Cluster("default", placement.Kind(k.kind), UNBOUNDED, 0.0)
            return [Cluster(plan, k.namespace, api_client(url, token, ca), k.request_timeout_s)]
        try:
            text = Path(k.clusters).read_text()
        except OSError as exc:
            raise OrchestratorError(f"ARCOORD_KUBERNETES__CLUSTERS: cannot read {k.clusters}: {exc}") from None
        try:
            plans = placement.parse_clusters(text)
        except OrchestratorError as exc:
            raise OrchestratorError(f"ARCOORD_KUBERNETES__CLUSTERS ({k.clusters}): {exc}") from None
        out = []
        for plan in plans:
            missing = [f for f in ("api_url", "token_file", "ca_file") if not getattr(plan, f)]
            if missing:
                raise OrchestratorError(f"ARCOORD_KUBERNETES__CLUSTERS ({k.clusters}): cluster {plan.name} lacks "
                                        f"{', '.join(missing)}")  # fmt: skip
            api = api_client(plan.api_url, Path(plan.token_file), Path(plan.ca_file))
            out.append(Cluster(plan, plan.namespace or k.namespace, api, k.request_timeout_s))
        return out

    # -- rebuilding from the cluster ----------------------------------------------------------------------------

    def _adopt(self, cluster: Cluster) -> None:
        """Take over every device and space whose owner ``cluster`` holds."""
        from kubernetes.client import ApiException

        managed = f"{objects.MANAGED_BY}={objects.MANAGER}"
        try:
            owners = cluster.core.list_namespaced_config_map(cluster.namespace, label_selector=managed).items
        except ApiException as exc:
            raise OrchestratorError(
                f"cluster {cluster.name}: cannot list its ConfigMaps in {cluster.namespace}: {failure(exc)}"
            ) from None
        for owner in owners:
            stored = cluster.api.sanitize_for_serialization(owner)
            if objects.object_cluster(stored) not in ("", cluster.name):
                continue  # another cluster's, in a namespace two clusters share: adopted from there
            kind = (stored["metadata"].get("labels") or {}).get(objects.KIND_LABEL)
            try:
                if kind == "device":
                    record = objects.read_device_owner(stored)
                    with self._lock:
                        if record.spec.id in self._devices:
                            continue
                        device = _Device(record.spec, record.session, cluster.name, record.reason,
                                         stored["metadata"]["name"], stored, self._demand(record.spec), record.events,
                                         _created(stored))  # fmt: skip
                        self._devices[record.spec.id] = device
                        self._account(device, cluster)
                elif kind == "space":
                    spec = objects.read_space_owner(stored)
                    claim = objects.claim_name(self._k.name_prefix, spec.space) if self._claim_template else None
                    with self._lock:
                        if spec.space in self._spaces:
                            continue
                        entry = _Space(spec, cluster.name, stored["metadata"]["name"], stored, claim,
                                       self._map_demand(spec.space), _created(stored))  # fmt: skip
                        self._spaces[spec.space] = entry
                        self._ledger.set_globalmap(spec.space, cluster.name, entry.demand)
            except OrchestratorError as exc:
                log.error("cluster %s: %s (left alone)", cluster.name, exc)
        self._read_room(cluster)
        with self._lock:
            self._reachable.add(cluster.name)

    def _read_room(self, cluster: Cluster) -> None:
        """What the nodes of ``cluster`` that its pods may go on hold now, less what the pods bound to them request,
        for placement."""
        nodes = self._list_json(cluster, "nodes", cluster.core.list_node)
        if nodes is None:
            with self._lock:
                self._room.pop(cluster.name, None)
                self._on_nodes.pop(cluster.name, None)
            return
        # Bound pods of every namespace, what the scheduler counts against a node's allocatable.
        bound = "spec.nodeName!=,status.phase!=Succeeded,status.phase!=Failed"
        pods = self._list_json(cluster, "pods", cluster.core.list_pod_for_all_namespaces, field_selector=bound)
        tier = self._tiers.get(cluster.kind)
        loads = objects.node_loads(nodes, pods, *objects.scheduling_of(self._pod_template, tier), cluster.namespace)
        room = placement.NodeRoom.of(loads)
        with self._lock:
            before = self._room.get(cluster.name)
            self._room[cluster.name] = room
            self._on_nodes[cluster.name] = objects.own_pods(pods, cluster.namespace)
        total = room.total
        for resource, value in (("cpu_millicores", total.cpu_m), ("memory_mebibytes", total.memory_mib),
                                ("nodes", room.count)):  # fmt: skip
            NODE_ROOM.labels(cluster.name, resource).set(value)
        if before != room:
            others = "" if pods is not None else " (other workloads' pods not counted: they may not be listed)"
            if room.others.cpu_m or room.others.memory_mib:
                others = f" beside other workloads' {room.others.cpu_m} m and {room.others.memory_mib} MiB"
            log.info("cluster %s: %d schedulable nodes of its tier hold %d m CPU and %d MiB%s", cluster.name,
                     room.count, total.cpu_m, total.memory_mib, others)  # fmt: skip

    def _list_json(self, cluster: Cluster, what: str, call, **query) -> list[dict] | None:
        """The items of a cluster-wide list (``what``: nodes or pods), or None where the cluster refuses to list them
        (logged once: the chart's ClusterRole grants it)."""
        from kubernetes.client import ApiException

        try:
            # From the API server's cache, not etcd; read as plain JSON, which the client's models take about ten
            # times as long to build (a thousand nodes every watch pass).
            listed = call(resource_version="0", _preload_content=False, **query)
            try:
                items = json.loads(listed.data)["items"]
            finally:
                listed.release_conn()  # a response read unpreloaded keeps its connection until told
        except ApiException as exc:
            if exc.status != 403:
                API_ERRORS.labels(f"list_{what}").inc()
                raise OrchestratorError(f"cluster {cluster.name}: cannot list its {what}: {failure(exc)}") from None
            with self._lock:
                first = (cluster.name, what) not in self._unlisted
                self._unlisted.add((cluster.name, what))
            if first:
                counted = ("its configured capacity only" if what == "nodes"
                           else "the nodes' allocatable as if nothing else ran on them")  # fmt: skip
                log.warning("cluster %s: may not list its %s (%s): placement counts %s (the chart's ClusterRole "
                            "grants it)", cluster.name, what, failure(exc), counted)  # fmt: skip
            return None
        except (ValueError, KeyError, TypeError) as exc:
            API_ERRORS.labels(f"list_{what}").inc()
            raise OrchestratorError(f"cluster {cluster.name}: its {what} list is not JSON: {exc!r}") from None
        with self._lock:
            self._unlisted.discard((cluster.name, what))
        return items

    def _room_now(self) -> dict[str, placement.NodeRoom]:
        """Under the lock: each cluster's node room less what our devices' and maps' pods take of each node now (a
        pod's node as last read, or as it was bound since; one not yet bound takes nothing yet)."""
        taken: dict[str, dict[str, list[int]]] = {name: {} for name in self._room}
        # a device adopted past a shrunken capacity is not in the ledger, but its pod takes its node all the same
        for entry in (*self._devices.values(), *self._spaces.values()):
            node = self._on_nodes.get(entry.cluster, {}).get(entry.name) or entry.node
            if node and entry.cluster in taken:
                used = taken[entry.cluster].setdefault(node, [0, 0])
                used[0] += entry.demand.cpu_m
                used[1] += entry.demand.memory_mib
        return {name: room.less({n: (c, m) for n, (c, m) in taken[name].items()}) for name, room in self._room.items()}

    def _demand(self, spec: DeviceSpec) -> placement.Demand:
        budget = spec.latency_budget_ms or self._settings.default_latency_budget_ms
        return placement.demand_of(spec.space, spec.engines, budget, self._requests)

    def _account(self, device: _Device, cluster: Cluster) -> None:
        """Count a device found running on ``cluster`` (under the lock); one past the cluster's capacity (the clusters
        file shrank it) runs there all the same, and is logged and not counted."""
        try:
            self._ledger.allocate(device.spec.id, cluster.plan, device.demand)
        except OrchestratorError as exc:
            log.warning("cluster %s: %s (it runs there; not counted)", cluster.name, exc)

    def recorded_spaces(self) -> list[SpaceHandle]:
        return [self.space_status(space) for space in list(self._spaces)]

    def clusters(self) -> list[ClusterView]:
        out = []
        with self._lock:
            for cluster in self._clusters.values():
                configured, room = cluster.plan.capacity, self._room.get(cluster.name)
                total = None if room is None else room.total
                used = self._ledger.usage(cluster.name)
                unbounded = configured is UNBOUNDED
                free = None
                if room is not None or not unbounded:
                    left = self._ledger.free(cluster.plan, placement.within(configured, total))
                    free = (left.cpu_m, left.memory_mib)
                out.append(ClusterView(
                    cluster.name, cluster.kind, cluster.plan.rtt_ms, cluster.name in self._reachable, used.devices,
                    self._ledger.globalmaps_on(cluster.name), used.cpu_m, used.memory_mib,
                    None if unbounded else (configured.cpu_m, configured.memory_mib, configured.max_devices),
                    None if room is None else (total.cpu_m, total.memory_mib, room.count), free,
                    None if room is None or (cluster.name, "pods") in self._unlisted
                    else (room.others.cpu_m, room.others.memory_mib),
                ))  # fmt: skip
        return out

    # -- devices ------------------------------------------------------------------------------------------------

    def check_device(self, spec: DeviceSpec) -> None:
        plans = device_plan(spec, self._settings, image_vocabulary=True)
        objects.device_pod(self._pod_template, _unstored_owner(), spec, plans, None)  # TemplateError when it cannot

    def start_device(self, spec: DeviceSpec, session: SessionRecord | None = None) -> DeviceHandle:
        with self._lock:
            if self._closed.is_set():
                raise OrchestratorError("the kubernetes backend is closed")
            if spec.id in self._devices or spec.id in self._starting:
                raise DeviceExistsError(f"device {spec.id} is already running")
            self._starting.add(spec.id)
        try:
            started = time.monotonic()
            plans = device_plan(spec, self._settings, image_vocabulary=True)
            cluster, reason, demand = self._choose(spec)
            try:
                return self._start_on(cluster, reason, demand, spec, plans, session, started)
            except BaseException:
                with self._lock:
                    self._ledger.release(spec.id)
                raise
        finally:
            with self._lock:
                self._starting.discard(spec.id)

    def _start_on(self, cluster: Cluster, reason: str, demand: placement.Demand, spec: DeviceSpec, plans,
                  session: SessionRecord | None, started: float) -> DeviceHandle:  # fmt: skip

        body = objects.device_owner(self._k.name_prefix, cluster.namespace, spec, session, cluster.name, reason)
        owner = self._create_owner(cluster, body, str(spec.id), DeviceExistsError(
            f"device {spec.id} is already registered in cluster {cluster.name} (by another orchestrator)"))  # fmt: skip
        device = _Device(spec, session, cluster.name, reason, owner["metadata"]["name"], owner, demand)
        try:
            pod = objects.device_pod(self._pod_template, owner, spec, plans, self._tiers.get(cluster.kind))
            self._create_pod(cluster, self._with_bus(cluster, pod, owner, spec.space, spec.device), str(spec.id))
            stored = self._wait_ready(cluster, device.name, started + self._settings.start_timeout_s, str(spec.id))
        except BaseException:
            self._delete_owner(cluster, device.name)
            raise
        device.node = stored["spec"].get("nodeName") or ""
        DEVICE_START_SECONDS.labels(self.name).observe(time.monotonic() - started)
        with self._lock:
            self._devices[spec.id] = device
        log.info("%s: pod %s bound to %s in cluster %s (%s)", spec.id, device.name, device.node, cluster.name,
                 reason)  # fmt: skip
        return self._handle(device, stored)

    def _choose(self, spec: DeviceSpec) -> tuple[Cluster, str, placement.Demand]:
        """(the cluster placement chooses, why, the demand counted there for ``spec``); ``CapacityError`` when none
        can take it."""
        demand = self._demand(spec)
        plans = [c.plan for c in self._clusters.values()]
        with self._lock:
            decision = placement.place(demand, plans, self._ledger, reachable=self._reachable, room=self._room_now())
            if decision.cluster is None:
                PLACEMENTS.labels("refused").inc()
                raise CapacityError(f"{spec.id}: {decision.reason}", decision.retry_after_s)
            cluster = self._clusters[decision.cluster]
            self._ledger.allocate(spec.id, cluster.plan, demand)
        PLACEMENTS.labels(cluster.kind).inc()
        return cluster, decision.reason, demand

    def stop_device(self, device_id: DeviceId) -> None:
        with self._lock:
            device = self._devices.pop(device_id, None)
        if device is None:
            raise UnknownDeviceError(f"no device {device_id}")
        with self._lock:
            if self._ledger.cluster_of(device_id) is not None:
                self._ledger.release(device_id)
        self._delete_owner(self._clusters[device.cluster], device.name)
        log.info("%s: owner %s deleted (the garbage collector removes its pod)", device_id, device.name)

    def status(self, device_id: DeviceId) -> DeviceHandle:
        with self._lock:
            device = self._devices.get(device_id)
        if device is None:
            raise UnknownDeviceError(f"no device {device_id}")
        return self._handle(device, self._read_pod(self._clusters[device.cluster], device.name))

    def list(self) -> list[DeviceHandle]:
        with self._lock:
            devices = list(self._devices.values())
        pods = {name: self._pods(cluster) for name, cluster in self._clusters.items()}
        return [self._handle(d, pods[d.cluster].get(d.name)) for d in devices]

    def _handle(self, device: _Device, pod: dict | None) -> DeviceHandle:
        if pod is None:  # gone: the watcher creates it again
            plans = device_plan(device.spec, self._settings, image_vocabulary=True)
            services = [objects.ServiceStatus(p.name, "", 0, ServiceState.RESTARTING) for p in plans]
        else:
            services = objects.service_statuses(pod)
            device.node = (pod.get("spec") or {}).get("nodeName") or device.node
        kind = self._clusters[device.cluster].kind
        where = Placement(device.cluster, kind, device.reason, device.node)
        return DeviceHandle(device.spec.id, device.spec, services, device.started_at, device.session, where,
                            list(device.events))  # fmt: skip

    # -- spaces -------------------------------------------------------------------------------------------------

    def start_space(self, spec: SpaceSpec) -> SpaceHandle:

        if self._map_template is None:
            raise StartError(
                f"space {spec.space}: no global map pod template (ARCOORD_KUBERNETES__GLOBALMAP_TEMPLATE, the chart's "
                "globalmap-pod.yaml)"
            )
        with self._lock:
            if self._closed.is_set():
                raise OrchestratorError("the kubernetes backend is closed")
            if spec.space in self._spaces or spec.space in self._spaces_starting:
                raise SpaceExistsError(f"space {spec.space} is already served")
            self._spaces_starting.add(spec.space)
        try:
            started = time.monotonic()
            cluster, demand = self._space_cluster(spec.space)
            claim = self._ensure_claim(cluster, spec.space)
            body = objects.space_owner(self._k.name_prefix, cluster.namespace, spec, cluster.name)
            owner = self._create_owner(cluster, body, f"space {spec.space}", SpaceExistsError(
                f"space {spec.space}: cluster {cluster.name} serves it already"))  # fmt: skip
            entry = _Space(spec, cluster.name, owner["metadata"]["name"], owner, claim, demand)
            try:
                plan = space_plan(spec, self._settings, None)
                pod = objects.globalmap_pod(self._map_template, owner, spec, plan, claim, self._tiers.get(cluster.kind))
                self._create_pod(cluster, self._with_bus(cluster, pod, owner, spec.space), f"space {spec.space}")
                stored = self._wait_ready(cluster, entry.name, started + self._settings.start_timeout_s,
                                          f"space {spec.space}")  # fmt: skip
            except BaseException:
                self._delete_owner(cluster, entry.name)
                raise
            entry.node = stored["spec"].get("nodeName") or ""
            GLOBALMAP_START_SECONDS.labels(self.name).observe(time.monotonic() - started)
            with self._lock:
                self._spaces[spec.space] = entry
                self._ledger.set_globalmap(spec.space, cluster.name, entry.demand)
            log.info("space %s: global map pod %s in cluster %s, store %s", spec.space, entry.name, cluster.name,
                     f"on claim {claim}" if claim else "in an emptyDir (lost with the pod)")  # fmt: skip
            return self._space_handle(entry, stored)
        finally:
            with self._lock:
                self._spaces_starting.discard(spec.space)

    def _map_demand(self, space: str) -> placement.Demand:
        """What a global map's pod requests, as placement counts it: no latency budget (it is off the pose path)."""
        cpu_m, memory_mib = self._map_requests
        return placement.Demand(space, cpu_m, memory_mib, float("inf"), 0.0)

    def _space_cluster(self, space: str) -> tuple[Cluster, placement.Demand]:
        """Where the space's global map goes, with what it requests there: as a device without a latency budget
        would (off the pose path), so that the space's devices, which placement keeps with it where their budget
        allows, follow it."""
        demand = self._map_demand(space)
        with self._lock:
            decision = placement.place(demand, [c.plan for c in self._clusters.values()], self._ledger,
                                       reachable=self._reachable, room=self._room_now())  # fmt: skip
        if decision.cluster is None:
            raise CapacityError(f"space {space}: {decision.reason}", decision.retry_after_s)
        return self._clusters[decision.cluster], demand

    def _ensure_claim(self, cluster: Cluster, space: str) -> str | None:
        from kubernetes.client import ApiException

        if self._claim_template is None:
            return None
        body = objects.globalmap_claim(self._claim_template, self._k.name_prefix, cluster.namespace, space)
        try:
            cluster.core.create_namespaced_persistent_volume_claim(cluster.namespace, body)
        except ApiException as exc:
            if exc.status != 409:  # 409: the claim the space's map left when it stopped, with its store
                API_ERRORS.labels("create_claim").inc()
                raise StartError(f"space {space}: cluster {cluster.name} refused its claim: {failure(exc)}") from None
        return body["metadata"]["name"]

    def stop_space(self, space: str) -> None:
        with self._lock:
            entry = self._spaces.pop(space, None)
        if entry is None:
            raise UnknownSpaceError(f"no space {space} is served")
        with self._lock:
            self._ledger.set_globalmap(space, None)
        self._delete_owner(self._clusters[entry.cluster], entry.name)
        log.info("space %s: owner %s deleted (its claim and store stay)", space, entry.name)

    def erase_space(self, space: str) -> None:
        from kubernetes.client import ApiException

        if self._claim_template is None:
            return
        name = objects.claim_name(self._k.name_prefix, space)
        for cluster in self._clusters.values():
            try:
                cluster.core.delete_namespaced_persistent_volume_claim(name, cluster.namespace)
                log.info("space %s: claim %s deleted from cluster %s", space, name, cluster.name)
            except ApiException as exc:
                if exc.status != 404:
                    API_ERRORS.labels("delete_claim").inc()
                    raise OrchestratorError(f"space {space}: cannot delete its claim {name}: {failure(exc)}") from None

    def space_status(self, space: str) -> SpaceHandle:
        with self._lock:
            entry = self._spaces.get(space)
        if entry is None:
            raise UnknownSpaceError(f"no space {space} is served")
        return self._space_handle(entry, self._read_pod(self._clusters[entry.cluster], entry.name))

    def _space_handle(self, entry: _Space, pod: dict | None) -> SpaceHandle:
        if pod is None:
            status = objects.ServiceStatus(objects.GLOBALMAP, "", 0, ServiceState.RESTARTING)
        else:
            status = objects.globalmap_status(pod)
        store = f"{entry.cluster}: persistentvolumeclaim/{entry.claim}" if entry.claim else None
        return SpaceHandle(entry.spec, status, store, entry.started_at)

    def close(self) -> None:
        self._closed.set()
        self._watcher.join(timeout=self._k.watch_interval_s + self._k.request_timeout_s)
        for cluster in self._clusters.values():
            cluster.api.close()

    # -- the API ------------------------------------------------------------------------------------------------

    def _create_owner(self, cluster: Cluster, body: dict, label: str, exists: OrchestratorError) -> dict:
        """The stored owner ConfigMap ``body``; ``exists`` raised when one of its name is there already."""
        from kubernetes.client import ApiException

        try:
            return cluster.api.sanitize_for_serialization(
                cluster.core.create_namespaced_config_map(cluster.namespace, body)
            )
        except ApiException as exc:
            API_ERRORS.labels("create_owner").inc()
            if exc.status == 409:
                raise exists from None
            raise StartError(f"{label}: cluster {cluster.name} refused its ConfigMap: {failure(exc)}") from None

    def _create_pod(self, cluster: Cluster, pod: dict, label: str) -> None:
        from kubernetes.client import ApiException

        try:
            cluster.core.create_namespaced_pod(cluster.namespace, pod)
        except ApiException as exc:
            API_ERRORS.labels("create_pod").inc()
            raise StartError(f"{label}: cluster {cluster.name} refused its pod: {failure(exc)}") from None

    def _wait_ready(self, cluster: Cluster, name: str, deadline: float, label: str) -> dict:
        """The stored pod once bound, running and every container ready; else ``StartError`` with the reason the
        cluster gives (its conditions, a container's waiting reason)."""
        while True:
            pod = self._read_pod(cluster, name)
            if pod is not None:
                statuses = objects.service_statuses(pod)
                if all(s.state is ServiceState.SERVING for s in statuses):
                    return pod
                if any(s.state is ServiceState.EXITED for s in statuses):
                    raise StartError(f"{label}: pod {name} failed: {_why(pod)}")
            if time.monotonic() > deadline:
                why = _why(pod) if pod is not None else "the pod is gone"
                raise StartError(f"{label}: pod {name} not ready within {self._settings.start_timeout_s:.0f} s: {why}")
            time.sleep(POLL_S)

    def _read_pod(self, cluster: Cluster, name: str) -> dict | None:
        from kubernetes.client import ApiException

        try:
            return cluster.api.sanitize_for_serialization(cluster.core.read_namespaced_pod(name, cluster.namespace))
        except ApiException as exc:
            if exc.status == 404:
                return None
            API_ERRORS.labels("read_pod").inc()
            raise OrchestratorError(f"cluster {cluster.name}: cannot read pod {name}: {failure(exc)}") from None

    def _pods(self, cluster: Cluster) -> dict[str, dict]:
        from kubernetes.client import ApiException

        try:
            listed = cluster.core.list_namespaced_pod(
                cluster.namespace, label_selector=f"{objects.MANAGED_BY}={objects.MANAGER}"
            )
        except ApiException as exc:
            API_ERRORS.labels("list_pods").inc()
            raise OrchestratorError(f"cluster {cluster.name}: cannot list pods: {failure(exc)}") from None
        return {p.metadata.name: cluster.api.sanitize_for_serialization(p) for p in listed.items}

    def _delete_owner(self, cluster: Cluster, name: str) -> None:
        from kubernetes.client import ApiException, V1DeleteOptions

        try:
            background = V1DeleteOptions(propagation_policy="Background")  # the garbage collector removes the pod
            cluster.core.delete_namespaced_config_map(name, cluster.namespace, body=background)
        except ApiException as exc:
            if exc.status != 404:
                API_ERRORS.labels("delete_owner").inc()
                log.error("cluster %s: cannot delete %s: %s", cluster.name, name, failure(exc))

    # -- watching -----------------------------------------------------------------------------------------------

    def _watch(self) -> None:
        while not self._closed.wait(self._k.watch_interval_s):
            for cluster in list(self._clusters.values()):
                try:
                    if cluster.name not in self._reachable:
                        self._adopt(cluster)  # it answers again (or for the first time)
                    else:
                        self._read_room(cluster)
                    self._mend(cluster)
                except Exception as exc:  # an unreachable cluster must not stop the others' watch
                    API_ERRORS.labels("watch").inc()
                    with self._lock:
                        was = cluster.name in self._reachable
                        self._reachable.discard(cluster.name)
                    if was:
                        log.warning("cluster %s: unreachable, no device is placed on it until it answers: %s",
                                    cluster.name, exc)  # fmt: skip

    def _mend(self, cluster: Cluster) -> None:
        """Create again the pods of ``cluster`` that failed or went, and record it with their device."""
        pods = self._pods(cluster)
        with self._lock:
            devices = [d for d in self._devices.values() if d.cluster == cluster.name]
            spaces = [s for s in self._spaces.values() if s.cluster == cluster.name]
        for device in devices:
            event = self._mend_pod(cluster, pods.get(device.name), device.name, lambda: self._device_pod(device))
            if event:
                self._record(cluster, device, event)
        for entry in spaces:
            event = self._mend_pod(cluster, pods.get(entry.name), entry.name, lambda: self._map_pod(entry))
            if event:
                log.warning("space %s: %s", entry.spec.space, event)

    def _mend_pod(self, cluster: Cluster, pod: dict | None, name: str, build) -> str:
        """What was done to the pod ``name`` ("" when nothing was needed)."""
        from kubernetes.client import ApiException

        if pod is not None:
            phase = (pod.get("status") or {}).get("phase")
            if phase not in ("Failed", "Succeeded") or pod["metadata"].get("deletionTimestamp"):
                return ""
            why = _why(pod)
            try:
                cluster.core.delete_namespaced_pod(name, cluster.namespace, grace_period_seconds=0)
            except ApiException as exc:
                if exc.status != 404:
                    raise
            return f"pod {name} {phase.lower()} ({why}): deleted, to be created again"
        with self._lock:  # stopped meanwhile: nothing to create
            if not any(d.name == name for d in self._devices.values()) and not any(
                s.name == name for s in self._spaces.values()
            ):
                return ""
        try:
            cluster.core.create_namespaced_pod(cluster.namespace, build())
        except ApiException as exc:
            if exc.status == 409:  # still being deleted
                return ""
            raise
        PODS_RECREATED.labels("globalmap" if "-space-" in name else "device").inc()
        return f"pod {name} was gone: created again"

    def _device_pod(self, device: _Device) -> dict:
        plans = device_plan(device.spec, self._settings, image_vocabulary=True)
        cluster = self._clusters[device.cluster]
        pod = objects.device_pod(self._pod_template, device.owner, device.spec, plans, self._tiers.get(cluster.kind))
        return self._with_bus(cluster, pod, device.owner, device.spec.space, device.spec.device)

    def _map_pod(self, entry: _Space) -> dict:
        plan = space_plan(entry.spec, self._settings, None)
        cluster = self._clusters[entry.cluster]
        pod = objects.globalmap_pod(self._map_template, entry.owner, entry.spec, plan, entry.claim,
                                    self._tiers.get(cluster.kind))  # fmt: skip
        return self._with_bus(cluster, pod, entry.owner, entry.spec.space)

    def _record(self, cluster: Cluster, device: _Device, event: str) -> None:
        from kubernetes.client import ApiException

        stamped = f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {event}"
        log.warning("%s: %s", device.spec.id, event)
        with self._lock:
            device.events = (device.events + [stamped])[-objects.MAX_EVENTS :]
            events = list(device.events)
        try:
            cluster.core.patch_namespaced_config_map(device.name, cluster.namespace,
                                                     {"data": {"events.json": json.dumps(events)}})  # fmt: skip
        except ApiException as exc:
            API_ERRORS.labels("record_event").inc()
            log.error("%s: the event was not kept in %s: %s", device.spec.id, device.name, failure(exc))


def _created(stored: dict) -> float:
    import datetime

    stamp = stored["metadata"].get("creationTimestamp")
    try:
        return datetime.datetime.fromisoformat(str(stamp).replace("Z", "+00:00")).timestamp()
    except ValueError:
        return time.time()


def _unstored_owner() -> dict:
    return {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": "check", "namespace": "check", "uid": "-"}}


def _why(pod: dict) -> str:
    """The cluster's reason a pod is not ready: a false condition's message, a container's waiting reason."""
    status = pod.get("status") or {}
    reasons = []
    for condition in status.get("conditions") or []:
        if condition.get("status") != "True" and (condition.get("message") or condition.get("reason")):
            reasons.append(f"{condition['type']}: {condition.get('message') or condition.get('reason')}")
    for container in status.get("containerStatuses") or []:
        for kind, state in (container.get("state") or {}).items():
            if kind != "running" and state and (state.get("reason") or state.get("message")):
                reasons.append(f"{container['name']} {kind}: {state.get('reason', '')} {state.get('message', '')}"
                               .strip())  # fmt: skip
    if not status.get("phase") or status.get("phase") == "Pending" and not (pod.get("spec") or {}).get("nodeName"):
        reasons = reasons or ["not scheduled yet"]
    return "; ".join(reasons) or f"phase {status.get('phase', '?')}"

