"""The Kubernetes objects of the kubernetes backend, as plain manifests (dicts), built from the chart's templates.

Pure: no API calls. Per device, an owner ConfigMap (``<prefix>-dev-<slug>``: the registration, its session and
what happened to it) and its pipeline pod of the same name, owned by it (``ownerReferences``: deleting the
ConfigMap makes the garbage collector remove the pod). Per space, an owner ConfigMap (``<prefix>-space-<slug>``:
its quotas) and its global map's pod, owned by it, on a PersistentVolumeClaim (``<prefix>-map-<slug>``) that
is not owned: it outlives the pod and is deleted only when the space is erased.

The templates' env entries with an empty value are filled in from ``device_plan`` / ``space_plan`` (and the
entries the plan has and the template lacks are added); an entry the template sets (a value or a ``valueFrom``,
such as the store key's secretKeyRef) stays as the chart set it.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
from dataclasses import dataclass

from arcoord.common.errors import ArcoordError, OrchestratorError
from arcoord.orchestrator.backends.base import (
    GLOBALMAP,
    DeviceId,
    DeviceSpec,
    ServicePlan,
    ServiceState,
    ServiceStatus,
    SessionRecord,
    SpaceSpec,
)
from arcoord.orchestrator.placement import NodeLoad

GROUP = "arcoord.io"
MANAGED_BY = "app.kubernetes.io/managed-by"
MANAGER = "arcoord-orchestrator"
KIND_LABEL = f"{GROUP}/object"  # "device" | "space": what an owner ConfigMap records
SPACE_LABEL = f"{GROUP}/space"
DEVICE_LABEL = f"{GROUP}/device"
KEY_LABEL = f"{GROUP}/key"  # a hash of space/device (ids may be too long or shaped wrong for a label value)
SPACE_ANNOTATION = f"{GROUP}/space"
DEVICE_ANNOTATION = f"{GROUP}/device"
CLUSTER_ANNOTATION = f"{GROUP}/cluster"
REASON_ANNOTATION = f"{GROUP}/placement-reason"
MAX_EVENTS = 20  # kept per device in its ConfigMap, newest last
STORE_VOLUME = "store"  # the global map template's volume its store lives on
# On an authenticated bus a template's pod holds its tenant's router beside its services, and a volume per container
# (bus-<container>) of that container's files in the tenant's bus Secret: the CA's certificate and its own
# certificate and key (<container>.pem, <container>.key), and for the router its configuration (router.json).
ROUTER_CONTAINER = "router"
BUS_VOLUME_PREFIX = "bus-"
ROUTER_CONFIG_KEY = "router.json"
CA_CERT = "ca.pem"
BUS_MOUNT = "/run/arcoord/bus"  # where each container mounts its bus files: the CA's, its own as service.*
SERVICE_CERT, SERVICE_KEY = "service.pem", "service.key"

_LABEL_VALUE = re.compile(r"(([A-Za-z0-9][-A-Za-z0-9_.]*)?[A-Za-z0-9])?")
_NAME_LENGTH = 63  # a pod's name is its hostname: a DNS label


class TemplateError(OrchestratorError):
    """A chart template lacks what the backend fills in (a container of an engine, the store volume, ...)."""


def _slug(text: str, length: int) -> str:
    return re.sub(r"[^a-z0-9-]+", "-", text.lower()).strip("-")[:length].strip("-")


def _key(*parts: str) -> str:
    return hashlib.sha256("/".join(parts).encode()).hexdigest()[:16]


def object_name(prefix: str, what: str, *ids: str) -> str:
    """``<prefix>-<what>-<readable ids>-<hash>``: a DNS label, unique per ids (ids differing only in case or in
    characters a name cannot hold get different hashes)."""
    digest = _key(*ids)[:8]
    head = f"{prefix}-{what}-"
    room = _NAME_LENGTH - len(head) - len(digest) - 1
    if room < 1:
        raise OrchestratorError(f"ARCOORD_KUBERNETES__NAME_PREFIX={prefix!r} is too long for object names")
    readable = _slug("-".join(ids), room)
    return f"{head}{readable}-{digest}" if readable else f"{head}{digest}"


def device_labels(device_id: DeviceId) -> dict[str, str]:
    labels = {MANAGED_BY: MANAGER, KEY_LABEL: _key(*device_id)}
    for label, value in ((SPACE_LABEL, device_id.space), (DEVICE_LABEL, device_id.device)):
        if len(value) <= 63 and _LABEL_VALUE.fullmatch(value):
            labels[label] = value  # for `kubectl get pods -l arcoord.io/space=demo`
    return labels


def space_labels(space: str) -> dict[str, str]:
    labels = {MANAGED_BY: MANAGER, KEY_LABEL: _key(space)}
    if len(space) <= 63 and _LABEL_VALUE.fullmatch(space):
        labels[SPACE_LABEL] = space
    return labels


def selector(labels: dict[str, str]) -> str:
    return ",".join(f"{k}={v}" for k, v in sorted(labels.items()))


# -- owners -----------------------------------------------------------------------------------------------------


def device_owner(prefix: str, namespace: str, spec: DeviceSpec, session: SessionRecord | None, cluster: str,
                 reason: str) -> dict:  # fmt: skip
    """The device's ConfigMap: what a restarted orchestrator rebuilds the device from."""
    record = spec.to_dict()
    data = {"device.json": json.dumps(record), "events.json": "[]"}
    if session is not None:
        data["session.json"] = json.dumps(session.to_dict())
    return {
        "apiVersion": "v1",
        "kind": "ConfigMap",
        "metadata": {
            "name": object_name(prefix, "dev", *spec.id),
            "namespace": namespace,
            "labels": {**device_labels(spec.id), KIND_LABEL: "device"},
            "annotations": {SPACE_ANNOTATION: spec.space, DEVICE_ANNOTATION: spec.device, CLUSTER_ANNOTATION: cluster,
                            REASON_ANNOTATION: reason},  # fmt: skip
        },
        "data": data,
    }


@dataclass(frozen=True)
class DeviceRecord:
    spec: DeviceSpec
    session: SessionRecord | None
    cluster: str
    reason: str
    events: list[str]


def read_device_owner(config_map: dict) -> DeviceRecord:
    """The device a ConfigMap of ``device_owner`` records; ``OrchestratorError`` when it is not one."""
    name = config_map.get("metadata", {}).get("name", "?")
    try:
        data = config_map["data"]
        spec = DeviceSpec.from_dict(json.loads(data["device.json"]))
        session = SessionRecord.from_dict(json.loads(data["session.json"])) if "session.json" in data else None
        events = [str(e) for e in json.loads(data.get("events.json", "[]"))]
    except (KeyError, TypeError, ValueError, ArcoordError) as exc:
        raise OrchestratorError(f"ConfigMap {name} is not a device record: {exc!r}") from None
    annotations = config_map["metadata"].get("annotations") or {}
    return DeviceRecord(spec, session, annotations.get(CLUSTER_ANNOTATION, ""), annotations.get(REASON_ANNOTATION, ""),
                        events)  # fmt: skip


def object_cluster(stored: dict) -> str:
    """The cluster an owner says it was created in ("" when it says none)."""
    return (stored.get("metadata", {}).get("annotations") or {}).get(CLUSTER_ANNOTATION, "")


def space_owner(prefix: str, namespace: str, spec: SpaceSpec, cluster: str) -> dict:
    record = {"space": spec.space, "max_anchors": spec.max_anchors, "anchor_ttl_s": spec.anchor_ttl_s,
              "max_devices": spec.max_devices}  # fmt: skip
    return {
        "apiVersion": "v1",
        "kind": "ConfigMap",
        "metadata": {
            "name": object_name(prefix, "space", spec.space),
            "namespace": namespace,
            "labels": {**space_labels(spec.space), KIND_LABEL: "space"},
            "annotations": {SPACE_ANNOTATION: spec.space, CLUSTER_ANNOTATION: cluster},
        },
        "data": {"space.json": json.dumps(record)},
    }


def read_space_owner(config_map: dict) -> SpaceSpec:
    name = config_map.get("metadata", {}).get("name", "?")
    try:
        record = json.loads(config_map["data"]["space.json"])
        return SpaceSpec(record["space"], int(record["max_anchors"]), float(record["anchor_ttl_s"]),
                         record.get("max_devices"))  # fmt: skip
    except (KeyError, TypeError, ValueError) as exc:
        raise OrchestratorError(f"ConfigMap {name} is not a space record: {exc!r}") from None


def owner_reference(owner: dict) -> dict:
    """What makes the garbage collector delete the owned object with ``owner`` (a stored object: it has a uid)."""
    meta = owner["metadata"]
    return {"apiVersion": owner.get("apiVersion", "v1"), "kind": owner.get("kind", "ConfigMap"), "name": meta["name"],
            "uid": meta["uid"], "controller": True, "blockOwnerDeletion": True}  # fmt: skip


# -- pods -------------------------------------------------------------------------------------------------------


def _env(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container.get("env") or []}


def env_value(container: dict, name: str) -> str:
    return str(_env(container).get(name, {}).get("value") or "")


def _fill_env(container: dict, values: dict[str, str]) -> None:
    """Fill the template's empty entries and add the missing ones; what the template sets stays."""
    entries = container.setdefault("env", [])
    present = _env(container)
    for name, value in values.items():
        entry = present.get(name)
        if entry is None:
            entries.append({"name": name, "value": value})
        elif not entry.get("value") and "valueFrom" not in entry:
            entry["value"] = value


def _service_of(container: dict) -> str:
    """The service a template's container runs, as ``device_plan`` names it (``engine:<preset>``)."""
    engine = env_value(container, "ARCOORD_ENGINE")
    return f"engine:{engine}" if engine else container["name"]


def _place(pod_spec: dict, tier: dict | None) -> None:
    if tier is not None:
        pod_spec["nodeSelector"] = dict(tier.get("nodeSelector") or {})
        pod_spec["tolerations"] = list(tier.get("tolerations") or [])


def device_pod(template: dict, owner: dict, spec: DeviceSpec, plans: list[ServicePlan], tier: dict | None) -> dict:
    """The device's pipeline pod: the template's decoder, selector and the containers of the engines ``spec``
    names (the others dropped), their env filled from ``plans``, owned by ``owner`` and placed on ``tier``."""
    pod = copy.deepcopy(template)
    containers = pod.get("spec", {}).get("containers") or []
    routers = [c for c in containers if c["name"] == ROUTER_CONTAINER]
    by_service = {_service_of(c): c for c in containers if c["name"] != ROUTER_CONTAINER}
    missing = [p.name for p in plans if p.name not in by_service]
    if missing:
        raise TemplateError(
            f"the pipeline pod template has no container for {', '.join(missing)} (it has "
            f"{', '.join(by_service) or 'none'}): add the engine to the chart's pipeline.engines"
        )
    wanted = {p.name for p in plans}
    pod["spec"]["containers"] = routers + [c for name, c in by_service.items() if name in wanted]
    ids = {"ARCOORD_SPACE": spec.space, "ARCOORD_DEVICE": spec.device}
    for plan in plans:
        _fill_env(by_service[plan.name], {**ids, **plan.env})
    _own(pod, owner, device_labels(spec.id), {SPACE_ANNOTATION: spec.space, DEVICE_ANNOTATION: spec.device})
    _place(pod["spec"], tier)
    return pod


def _own(obj: dict, owner: dict, labels: dict[str, str], annotations: dict[str, str]) -> None:
    meta = obj.setdefault("metadata", {})
    meta["name"] = owner["metadata"]["name"]
    meta["namespace"] = owner["metadata"]["namespace"]
    meta["labels"] = {**(meta.get("labels") or {}), **labels}
    meta["annotations"] = {**(meta.get("annotations") or {}), **annotations}
    meta["ownerReferences"] = [owner_reference(owner)]


def claim_name(prefix: str, space: str) -> str:
    return object_name(prefix, "map", space)


def globalmap_claim(template: dict, prefix: str, namespace: str, space: str) -> dict:
    claim = copy.deepcopy(template)
    meta = claim.setdefault("metadata", {})
    meta["name"] = claim_name(prefix, space)
    meta["namespace"] = namespace
    meta["labels"] = {**(meta.get("labels") or {}), **space_labels(space)}
    meta["annotations"] = {**(meta.get("annotations") or {}), SPACE_ANNOTATION: space}
    return claim


def globalmap_pod(template: dict, owner: dict, spec: SpaceSpec, plan: ServicePlan, claim: str | None,
                  tier: dict | None) -> dict:  # fmt: skip
    """The space's global map pod: its store on the claim ``claim`` (None: an emptyDir, lost with the pod)."""
    pod = copy.deepcopy(template)
    containers = [c for c in pod.get("spec", {}).get("containers") or [] if c["name"] != ROUTER_CONTAINER]
    if len(containers) != 1:
        raise TemplateError(f"the global map pod template must hold one container beside its router, not "
                            f"{len(containers)}")  # fmt: skip
    volumes = pod["spec"].get("volumes") or []
    store = next((v for v in volumes if v.get("name") == STORE_VOLUME), None)
    if store is None:
        raise TemplateError(f"the global map pod template has no volume {STORE_VOLUME!r} for its store")
    for key in [k for k in store if k != "name"]:
        del store[key]
    if claim is None:
        store["emptyDir"] = {}
    else:
        store["persistentVolumeClaim"] = {"claimName": claim}
    env = {k: v for k, v in plan.env.items() if k != "ARCOORD_STORE_KEY"}  # the template's secretKeyRef gives it
    _fill_env(containers[0], {"ARCOORD_SPACE": spec.space, **env})
    _own(pod, owner, space_labels(spec.space), {SPACE_ANNOTATION: spec.space})
    _place(pod["spec"], tier)
    return pod


def bus_containers(pod: dict) -> dict[str, str]:
    """Container name -> the service it runs, as ``device_plan`` names it (``router`` for the tenant's router), of
    every container of ``pod`` that is on the bus."""
    return {c["name"]: ROUTER_CONTAINER if c["name"] == ROUTER_CONTAINER else _service_of(c)
            for c in pod["spec"]["containers"]}  # fmt: skip


def router_endpoints(pod: dict) -> tuple[str, str]:
    """(listen, upstream) of the pod's router: its container's ARCOORD_BUS__LISTEN and ARCOORD_BUS__CONNECT."""
    router = next((c for c in pod["spec"]["containers"] if c["name"] == ROUTER_CONTAINER), None)
    if router is None:
        raise TemplateError(f"the pod template has no {ROUTER_CONTAINER!r} container: an authenticated bus needs "
                            "the chart's bus.tls.enabled")  # fmt: skip
    listen, upstream = env_value(router, "ARCOORD_BUS__LISTEN"), env_value(router, "ARCOORD_BUS__CONNECT")
    if not listen or not upstream:
        raise TemplateError(f"the {ROUTER_CONTAINER!r} container of the pod template must set ARCOORD_BUS__LISTEN and "
                            "ARCOORD_BUS__CONNECT (its endpoint in the pod, and the shared router's)")  # fmt: skip
    return listen, upstream


def tenant_bus(pod: dict, secret_name: str | None) -> dict:
    """``pod`` (built from a template) with its bus volumes on the Secret ``secret_name``; with None (a plain bus),
    without its router and bus volumes. ``TemplateError`` if a container on the bus has no volume of its own."""
    spec = pod["spec"]
    volumes = spec.get("volumes") or []
    if secret_name is None:
        spec["containers"] = [c for c in spec["containers"] if c["name"] != ROUTER_CONTAINER]
        spec["volumes"] = [v for v in volumes if not v["name"].startswith(BUS_VOLUME_PREFIX)]
        for container in spec["containers"]:
            mounts = container.get("volumeMounts") or []
            container["volumeMounts"] = [m for m in mounts if not m["name"].startswith(BUS_VOLUME_PREFIX)]
        return pod
    names = {c["name"] for c in spec["containers"]}
    kept = []
    for volume in volumes:
        if volume["name"].startswith(BUS_VOLUME_PREFIX):
            if volume["name"].removeprefix(BUS_VOLUME_PREFIX) not in names:
                continue  # an engine the device does not run
            volume["secret"]["secretName"] = secret_name
        kept.append(volume)
    spec["volumes"] = kept
    lacking = sorted(n for n in names if not any(v["name"] == BUS_VOLUME_PREFIX + n for v in kept))
    if lacking:
        raise TemplateError(f"the pod template has no bus volume for {', '.join(lacking)} "
                            f"({BUS_VOLUME_PREFIX}<container>, from the tenant's bus Secret)")  # fmt: skip
    return pod


def bus_secret(owner: dict, files: dict[str, bytes]) -> dict:
    """The tenant's bus Secret: ``files`` (certificates, keys, the router's configuration), named and owned as
    the pod is, so that it goes with its owner."""
    import base64

    secret = {"apiVersion": "v1", "kind": "Secret", "type": "Opaque",
              "data": {name: base64.b64encode(data).decode() for name, data in files.items()}}  # fmt: skip
    labels = {k: v for k, v in (owner["metadata"].get("labels") or {}).items() if k != KIND_LABEL}
    _own(secret, owner, labels, {})
    return secret


# -- status -----------------------------------------------------------------------------------------------------


def _port(container: dict, name: str) -> int:
    value = env_value(container, name)
    return int(value) if value.isdigit() else 0


def service_statuses(pod: dict) -> list[ServiceStatus]:
    """Each service of a stored pod (a dict as the API returns it), by its container's status."""
    status = pod.get("status") or {}
    ip = status.get("podIP") or ""
    phase = status.get("phase") or "Pending"
    by_name = {c["name"]: c for c in status.get("containerStatuses") or []}
    deleting = bool(pod.get("metadata", {}).get("deletionTimestamp"))
    out = []
    for container in pod["spec"]["containers"]:
        if container["name"] == ROUTER_CONTAINER:
            continue  # not a service: its services cannot serve without it
        port = _port(container, "ARCOORD_GRPC_PORT")
        observed = by_name.get(container["name"], {})
        restarts = int(observed.get("restartCount") or 0)
        state = observed.get("state") or {}
        if deleting:
            current = ServiceState.STOPPED
        elif phase in ("Failed", "Succeeded") or ("terminated" in state and restarts == 0):
            current = ServiceState.EXITED
        elif observed.get("ready"):
            current = ServiceState.SERVING
        elif restarts > 0:
            current = ServiceState.RESTARTING
        else:
            current = ServiceState.STARTING
        exit_code = (state.get("terminated") or (observed.get("lastState") or {}).get("terminated") or {}).get(
            "exitCode"
        )
        out.append(ServiceStatus(_service_of(container), f"{ip}:{port}" if ip and port else "",
                                 _port(container, "ARCOORD_METRICS_PORT"), current, None, exit_code, None,
                                 restarts, pod.get("metadata", {}).get("name", "")))  # fmt: skip
    return out


def globalmap_status(pod: dict) -> ServiceStatus:
    [service] = service_statuses(pod)
    service.name = GLOBALMAP
    return service


def container_requests(pod: dict) -> dict[str, tuple[int, int]]:
    """The CPU (millicores) and memory (MiB) each container of a pod (template) requests, by the service it runs
    (``decoder``, ``engine:<preset>``, ``selector``, ``globalmap``)."""
    out = {}
    for container in pod.get("spec", {}).get("containers") or []:
        requests = (container.get("resources") or {}).get("requests") or {}
        out[_service_of(container)] = (cpu_millicores(str(requests.get("cpu", "0"))),
                                       memory_mebibytes(str(requests.get("memory", "0"))))  # fmt: skip
    return out


# -- nodes ------------------------------------------------------------------------------------------------------


def scheduling_of(template: dict, tier: dict | None) -> tuple[dict[str, str], list[dict]]:
    """The nodeSelector and tolerations a pod of ``template`` placed on ``tier`` gets (as ``_place`` sets them)."""
    spec = (tier if tier is not None else template.get("spec")) or {}
    return dict(spec.get("nodeSelector") or {}), list(spec.get("tolerations") or [])


def tolerates(tolerations: list[dict], taint: dict) -> bool:
    """Whether one of ``tolerations`` matches ``taint``, by the rules of the scheduler's TaintToleration."""
    for toleration in tolerations:
        effect = toleration.get("effect") or ""
        if effect and effect != taint.get("effect"):
            continue
        key = toleration.get("key") or ""
        if key and key != taint.get("key"):
            continue
        if (toleration.get("operator") or "Equal") == "Exists":
            return True
        if (toleration.get("value") or "") == (taint.get("value") or ""):
            return True
    return False


def node_schedulable(node: dict, node_selector: dict[str, str], tolerations: list[dict]) -> bool:
    """Whether a pod with ``node_selector`` and ``tolerations`` may go on ``node`` (a stored Node): Ready, not
    cordoned, its labels matching, each of its NoSchedule and NoExecute taints tolerated."""
    spec, status = node.get("spec") or {}, node.get("status") or {}
    if spec.get("unschedulable"):
        return False
    if not any(c.get("type") == "Ready" and c.get("status") == "True" for c in status.get("conditions") or []):
        return False
    labels = (node.get("metadata") or {}).get("labels") or {}
    if any(labels.get(k) != v for k, v in node_selector.items()):
        return False
    return all(tolerates(tolerations, t) for t in spec.get("taints") or []
               if t.get("effect") in ("NoSchedule", "NoExecute"))  # fmt: skip


def _allocatable(node: dict) -> tuple[int, int]:
    allocatable = (node.get("status") or {}).get("allocatable") or {}
    return cpu_millicores(str(allocatable.get("cpu", "0"))), memory_mebibytes(str(allocatable.get("memory", "0")))


def node_loads(nodes: list[dict], pods: list[dict] | None, node_selector: dict[str, str], tolerations: list[dict],
               namespace: str) -> list[NodeLoad]:  # fmt: skip
    """Each node a pod may go on (``node_schedulable``) with its allocatable (the kubelet's figures, net of what the
    node reserves for itself) and what the stored ``pods`` bound to it request, other than
    arcoord's own (this manager's pods in ``namespace``, which placement's ledger counts). ``pods`` None: not known,
    nothing counted."""
    from decimal import Decimal

    from kubernetes.utils import parse_quantity

    sizes = {(node.get("metadata") or {}).get("name", ""): _allocatable(node) for node in nodes
             if node_schedulable(node, node_selector, tolerations)}  # fmt: skip
    taken: dict[str, list[Decimal]] = {}  # node -> [cpu cores, memory bytes]
    for pod in pods or ():
        spec, meta = pod.get("spec") or {}, pod.get("metadata") or {}
        node = spec.get("nodeName")
        if node not in sizes or (pod.get("status") or {}).get("phase") in ("Succeeded", "Failed"):
            continue  # a finished pod holds nothing (the scheduler counts it no more)
        if _ours(meta, namespace):
            continue
        used = taken.setdefault(node, [Decimal(0), Decimal(0)])
        for i, resource in enumerate(("cpu", "memory")):
            # As the scheduler counts a pod: its containers run together, its init containers one at a time first.
            running = sum(_requested(spec.get("containers"), resource), Decimal(0))
            used[i] += max([running, *_requested(spec.get("initContainers"), resource)])
            used[i] += parse_quantity(str((spec.get("overhead") or {}).get(resource, "0")))
    loads = []
    for name, (cpu_m, memory_mib) in sizes.items():
        cpu, memory = taken.get(name, (Decimal(0), Decimal(0)))
        loads.append(NodeLoad(cpu_m, memory_mib, int(cpu * 1000), int(round(memory / (1 << 20))), name))
    return loads


def own_pods(pods: list[dict] | None, namespace: str) -> dict[str, str]:
    """The node each of arcoord's own bound pods (this manager's in ``namespace``) is on, by pod name."""
    return {pod["metadata"]["name"]: pod["spec"]["nodeName"] for pod in pods or ()
            if _ours(pod.get("metadata") or {}, namespace) and (pod.get("spec") or {}).get("nodeName")}  # fmt: skip


def _ours(meta: dict, namespace: str) -> bool:
    return meta.get("namespace") == namespace and (meta.get("labels") or {}).get(MANAGED_BY) == MANAGER


def _requested(containers: list[dict] | None, resource: str) -> list:
    from kubernetes.utils import parse_quantity

    return [parse_quantity(str(((c.get("resources") or {}).get("requests") or {}).get(resource, "0")))
            for c in containers or []]  # fmt: skip


def cpu_millicores(quantity: str) -> int:
    from kubernetes.utils import parse_quantity  # the client's own reading of Kubernetes quantities

    return int(parse_quantity(quantity) * 1000)


def memory_mebibytes(quantity: str) -> int:
    from kubernetes.utils import parse_quantity

    return int(round(parse_quantity(quantity) / (1 << 20)))
