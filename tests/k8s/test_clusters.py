"""Placement across two clusters, each a real control plane of its own (two API servers on different ports): a
device goes where its latency budget and the room allow, a full cluster sends the next device to the other, a
cluster that stops answering is skipped, and a restarted backend finds every device in both. As in every test of
this folder, a stand-in plays the kubelet's part (no container runtime runs here)."""

from __future__ import annotations

import secrets

import pytest
import yaml

from arcoord.common.calibration import DeviceCalibration
from arcoord.orchestrator.backends import kubeobjects as objects
from arcoord.orchestrator.backends.base import CapacityError, ClusterView, DeviceSpec, VideoSpec
from arcoord.orchestrator.backends.kubernetes import KubernetesBackend
from arcoord.orchestrator.kubetesting import NodeSpec
from arcoord.orchestrator.settings import OrchestratorSettings
from arcoord.orchestrator.testing import wait_for
from tests.k8s.conftest import TIER_LABEL, start_cluster

NAMESPACE = "arcoord"
CALIBRATION = {"camera": {"width": 640, "height": 480, "fu": 458.0, "fv": 457.0, "cu": 320.0, "cv": 240.0},
               "imu": {"rate_hz": 200.0}}  # fmt: skip


def spec(device: str, budget_ms: float, preset: str = "vio") -> DeviceSpec:
    return DeviceSpec("lab", device, DeviceCalibration.from_dict(CALIBRATION), VideoSpec(640, 480, 30.0), preset,
                      budget_ms)  # fmt: skip


@pytest.fixture(scope="module")
def two_clusters(tmp_path_factory):
    """An edge cluster (3 ms from the gateway) and a cloud one (40 ms), one device of room each."""
    from kubernetes import client

    started = []
    try:
        for name, tier in (("edge-a", "edge"), ("cloud-b", "cloud")):
            node = NodeSpec(f"{name}-0", {TIER_LABEL: tier})
            plane, kubelet, api = start_cluster(tmp_path_factory.mktemp(name), [node])
            client.CoreV1Api(api).create_namespace(client.V1Namespace(metadata=client.V1ObjectMeta(name=NAMESPACE)))
            started.append((name, tier, plane, kubelet, api))
        yield started
    finally:
        for _, _, plane, kubelet, api in started:
            kubelet.stop()
            api.close()
            plane.close()


@pytest.fixture
def backend_of(two_clusters, chart_templates, tmp_path):
    entries = []
    for name, tier, plane, _, _ in two_clusters:
        token = tmp_path / f"{name}.token"
        token.write_text(plane.admin_token)
        # room for one device of vio: decoder 250m + vio 500m + selector 100m = 850m
        entries.append({"name": name, "kind": tier, "rtt_ms": 3 if tier == "edge" else 40, "api_url": plane.url,
                        "token_file": str(token), "ca_file": str(plane.ca_file),
                        "capacity": {"cpu_m": 1000, "memory_mib": 4096}})  # fmt: skip
    clusters = tmp_path / "clusters.yaml"
    clusters.write_text(yaml.safe_dump({"clusters": entries}))
    settings = OrchestratorSettings(
        backend="kubernetes", token_secret=secrets.token_hex(32), admin_token=secrets.token_hex(32),
        start_timeout_s=60.0, kubernetes=dict(
            namespace=NAMESPACE, name_prefix="ar-arcoord", clusters=clusters, pod_template=chart_templates /
            "device-pod.yaml", tiers=chart_templates / "tiers.yaml", watch_interval_s=0.3, request_timeout_s=2.0),
    )  # fmt: skip
    made = []

    def make() -> KubernetesBackend:
        made.append(KubernetesBackend(settings))
        return made[-1]

    yield make
    for backend in made:
        backend.close()


def pods_in(api) -> dict[str, dict]:
    from kubernetes import client

    core = client.CoreV1Api(api)
    return {p.metadata.name: api.sanitize_for_serialization(p) for p in core.list_namespaced_pod(NAMESPACE).items}


def test_budget_room_and_reach_decide_the_cluster(two_clusters, backend_of):
    (_, _, edge_plane, _, edge_api), (_, _, cloud_plane, _, cloud_api) = two_clusters
    backend = backend_of()

    # A budget that only the edge meets: 3 ms + 15 ms processing (vio 10, decoder and selector 5) <= 20 ms.
    near = backend.start_device(spec("near", 20.0))
    assert near.placement.cluster == "edge-a" and near.placement.node == "edge-a-0"
    assert "cloud-b: budget" not in near.placement.reason  # placed, not refused; the reason says why the edge
    name = objects.object_name("ar-arcoord", "dev", "lab", "near")
    stored = pods_in(edge_api)[name]  # the pod as the edge's API server stored it
    assert stored["spec"]["nodeSelector"] == {TIER_LABEL: "edge"} and stored["spec"]["nodeName"] == "edge-a-0"
    assert name not in pods_in(cloud_api)

    # A relaxed budget goes to the cloud (the edge is kept for what only it serves in time)...
    far = backend.start_device(spec("far", 200.0))
    assert far.placement.cluster == "cloud-b" and far.placement.kind == "cloud"
    assert pods_in(cloud_api)[objects.object_name("ar-arcoord", "dev", "lab", "far")]["spec"]["nodeName"] == "cloud-b-0"

    # What placement counts, as the API shows it: configured capacity, the nodes' room, requests and what is left.
    views = {v.name: v for v in backend.clusters()}
    assert views["edge-a"] == ClusterView("edge-a", "edge", 3.0, True, 1, 0, 850, 768, (1000, 4096, None),
                                          (8000, 16384, 1), (150, 3328), (0, 0))  # fmt: skip
    assert views["cloud-b"].kind == "cloud" and views["cloud-b"].free == (150, 3328)

    # ... and with both full the next is refused, with when to ask again.
    with pytest.raises(CapacityError, match="no cluster can take it now.*edge-a: full.*cloud-b: full") as refused:
        backend.start_device(spec("third", 200.0))
    assert refused.value.retry_after_s == 30.0

    # A budget no cluster can ever meet is refused without a retry.
    with pytest.raises(CapacityError, match="can ever take it.*budget") as never:
        backend.start_device(spec("never", 5.0))
    assert never.value.retry_after_s is None

    # Room comes back when a device goes: the cloud takes the next one.
    backend.stop_device(far.id)
    assert backend.start_device(spec("fourth", 200.0)).placement.cluster == "cloud-b"

    # A restarted backend finds every device in both clusters, and their room taken.
    backend.close()
    again = backend_of()
    assert sorted((h.id.device, h.placement.cluster) for h in again.list()) == [("fourth", "cloud-b"),
                                                                                 ("near", "edge-a")]  # fmt: skip
    with pytest.raises(CapacityError, match="can take it now"):
        again.start_device(spec("fifth", 200.0))
    again.stop_device(spec("near", 0.1 + 20).id)
    again.stop_device(spec("fourth", 200.0).id)
    wait_for(lambda: not pods_in(edge_api) and not pods_in(cloud_api), 20, "every pod gone")


def reachable(backend: KubernetesBackend) -> dict[str, bool]:
    return {view.name: view.reachable for view in backend.clusters()}


def test_an_unreachable_cluster_is_skipped_until_it_answers(two_clusters, backend_of):
    (_, _, _, _, edge_api), (_, _, cloud_plane, _, _) = two_clusters
    backend = backend_of()
    cloud_plane.processes["kube-apiserver"].send_signal(19)  # SIGSTOP: it stops answering, its port stays open
    try:
        wait_for(lambda: not reachable(backend)["cloud-b"], 30, "the cloud seen unreachable")
        placed = backend.start_device(spec("relaxed", 200.0))
        assert placed.placement.cluster == "edge-a"  # the cloud would be preferred, but does not answer
        with pytest.raises(CapacityError, match="cloud-b: unreachable") as refused:
            backend.start_device(spec("next", 200.0))
        assert refused.value.retry_after_s == 30.0
    finally:
        cloud_plane.processes["kube-apiserver"].send_signal(18)  # SIGCONT
    wait_for(lambda: reachable(backend)["cloud-b"], 30, "the cloud answering again")
    assert backend.start_device(spec("next", 200.0)).placement.cluster == "cloud-b"
    for device in ("relaxed", "next"):
        backend.stop_device(spec(device, 1.0).id)
