"""The kubernetes backend against a real API server, scheduler and controller manager (Kubernetes 1.20.2 on loopback),
with the chart's own templates. No kubelet runs here: a stand-in reports bound pods running and ready and removes
deleted ones (``arcoord.orchestrator.kubetesting.Kubelet``), so these tests show what the cluster stores and decides
(pods, owners, scheduling, garbage collection), not containers running."""

from __future__ import annotations

import base64
import logging
import secrets
import time
from pathlib import Path

import pytest
import yaml

from arcoord.common.calibration import DeviceCalibration
from arcoord.orchestrator.backends import kubeobjects as objects
from arcoord.orchestrator.backends.base import (
    CapacityError,
    DeviceSpec,
    ServiceState,
    SessionRecord,
    SpaceSpec,
    StartError,
    VideoSpec,
)
from arcoord.orchestrator.backends.kubernetes import KubernetesBackend
from arcoord.orchestrator.kubetesting import NodeSpec, wait_service_account
from arcoord.orchestrator.registry import DeviceRegistry
from arcoord.orchestrator.settings import OrchestratorSettings
from arcoord.orchestrator.testing import wait_for
from tests.k8s.conftest import TIER_LABEL

NAMESPACE = "arcoord"
CALIBRATION = {
    "camera": {"width": 640, "height": 480, "fu": 458.0, "fv": 457.0, "cu": 320.0, "cv": 240.0,
               "distortion_model": "radial-tangential", "distortion_coefficients": [-0.28, 0.07, 0.0002, 0.00002],
               "rate_hz": 30.0},
    "imu": {"rate_hz": 200.0},
}  # fmt: skip


def spec(device: str = "phone1", preset: str = "vio", space: str = "lab") -> DeviceSpec:
    return DeviceSpec(space, device, DeviceCalibration.from_dict(CALIBRATION), VideoSpec(640, 480, 30.0), preset)


@pytest.fixture(scope="module")
def namespace(cluster):
    from kubernetes import client

    _, _, api = cluster
    core = client.CoreV1Api(api)
    core.create_namespace(client.V1Namespace(metadata=client.V1ObjectMeta(name=NAMESPACE)))
    return core


@pytest.fixture
def settings_of(cluster, chart_templates, tmp_path):
    plane, _, _ = cluster
    token = tmp_path / "token"
    token.write_text(plane.admin_token)

    def make(top: dict | None = None, **kubernetes) -> OrchestratorSettings:
        values = dict(
            api_url=plane.url, token_file=token, ca_file=plane.ca_file, namespace=NAMESPACE, name_prefix="ar-arcoord",
            pod_template=chart_templates / "device-pod.yaml", globalmap_template=chart_templates / "globalmap-pod.yaml",
            tiers=chart_templates / "tiers.yaml", watch_interval_s=0.3,
        )  # fmt: skip
        values.update(kubernetes)
        return OrchestratorSettings(backend="kubernetes", token_secret=secrets.token_hex(32),
                                    admin_token=secrets.token_hex(32), start_timeout_s=60.0,
                                    kubernetes=values, **(top or {}))  # fmt: skip

    return make


@pytest.fixture
def backend_of(settings_of, namespace):
    made = []

    def make(top: dict | None = None, **kubernetes) -> KubernetesBackend:
        backend = KubernetesBackend(settings_of(top, **kubernetes))
        made.append(backend)
        return backend

    yield make
    for backend in made:
        backend.close()
    for config_map in namespace.list_namespaced_config_map(NAMESPACE, label_selector=objects.selector(
            {objects.MANAGED_BY: objects.MANAGER})).items:  # fmt: skip
        namespace.delete_namespaced_config_map(config_map.metadata.name, NAMESPACE, propagation_policy="Background")
    wait_for(lambda: not namespace.list_namespaced_pod(NAMESPACE).items, 20, "every pod gone")


def stored_pod(core, name: str) -> dict:
    return core.api_client.sanitize_for_serialization(core.read_namespaced_pod(name, NAMESPACE))


def env_of(container: dict) -> dict[str, str]:
    return {e["name"]: e.get("value", "") for e in container.get("env") or []}


def test_a_device_gets_one_pod_of_its_engines_owned_by_its_record(backend_of, namespace, chart_templates):
    backend = backend_of()
    session = SessionRecord(12345, 1.7e9, 1.7e9 + 3600)
    handle = backend.start_device(spec(preset="orbslam3+vio"), session)
    assert handle.state == "running"
    assert [s.name for s in handle.services] == ["decoder", "engine:orbslam3-mono-inertial", "engine:vio", "selector"]
    assert handle.placement.cluster == "default" and handle.placement.kind == "edge"
    assert handle.placement.node == "a-edge-0"  # the real scheduler, by the edge tier's nodeSelector

    name = objects.object_name("ar-arcoord", "dev", "lab", "phone1")
    pod = stored_pod(namespace, name)
    template = yaml.safe_load((chart_templates / "device-pod.yaml").read_text())
    containers = {c["name"]: c for c in pod["spec"]["containers"]}
    assert list(containers) == ["decoder", "engine-orbslam3-mono-inertial", "engine-vio", "selector"]
    for c in containers.values():
        env = env_of(c)
        assert env["ARCOORD_SPACE"] == "lab" and env["ARCOORD_DEVICE"] == "phone1"
        assert DeviceCalibration.from_json(env["ARCOORD_CALIBRATION"]).camera.distortion_coefficients[0] == -0.28
        # resources per container as the chart sets them for that engine
        [original] = [t for t in template["spec"]["containers"] if t["name"] == c["name"]]
        assert c["resources"]["requests"] == original["resources"]["requests"]
    assert env_of(containers["decoder"])["ARCOORD_WIDTH"] == "640"
    assert env_of(containers["selector"])["ARCOORD_ENGINES"] == "vio,orbslam3-mono-inertial"
    assert "ARCOORD_VOCABULARY" not in env_of(containers["engine-vio"])  # the ORB-SLAM3 image holds its own
    assert pod["spec"]["nodeSelector"] == {TIER_LABEL: "edge"}
    shm = {v["name"]: v for v in pod["spec"]["volumes"]}["shm"]
    assert shm["emptyDir"]["medium"] == "Memory"
    assert pod["metadata"]["labels"][objects.SPACE_LABEL] == "lab"
    assert pod["metadata"]["labels"][objects.DEVICE_LABEL] == "phone1"
    [owner] = pod["metadata"]["ownerReferences"]
    record = namespace.read_namespaced_config_map(name, NAMESPACE)
    assert owner["kind"] == "ConfigMap" and owner["uid"] == record.metadata.uid
    assert objects.read_device_owner(namespace.api_client.sanitize_for_serialization(record)).session == session

    # gRPC addresses: the pod's IP and each container's port
    port = env_of(containers["engine-vio"])["ARCOORD_GRPC_PORT"]
    assert handle.service("engine:vio").grpc == f"{pod['status']['podIP']}:{port}"


def test_deleting_a_device_removes_its_pod_through_its_owner(backend_of, namespace):
    backend = backend_of()
    backend.start_device(spec("phone2", "none"))
    name = objects.object_name("ar-arcoord", "dev", "lab", "phone2")
    backend.stop_device(spec("phone2").id)
    # The backend deleted the ConfigMap alone; the garbage collector marks the pod, the kubelet stand-in removes it.
    wait_for(lambda: not namespace.list_namespaced_pod(NAMESPACE, field_selector=f"metadata.name={name}").items,
             20, "the pod gone")  # fmt: skip
    assert not backend.list()


def test_a_restarted_backend_and_registry_rebuild_from_the_cluster(backend_of, settings_of, namespace):
    first = backend_of()
    session = SessionRecord(777, 1.7e9, 4.1e9)
    first.start_device(spec("phone3", "vio"), session)
    first.close()  # the orchestrator goes; its pods stay

    second = backend_of()
    [handle] = second.list()
    assert handle.id == spec("phone3").id and handle.session == session and handle.state == "running"
    registry = DeviceRegistry(second, settings_of())
    assert registry.restore_devices() == 1
    registration, _ = registry.get(spec("phone3").id)
    assert registration.session_id == 777
    second.stop_device(handle.id)


def test_a_failed_pod_is_created_again_and_the_event_kept(backend_of, cluster, namespace):
    _, kubelet, _ = cluster
    backend = backend_of()
    backend.start_device(spec("phone4", "none"))
    name = objects.object_name("ar-arcoord", "dev", "lab", "phone4")
    first_uid = namespace.read_namespaced_pod(name, NAMESPACE).metadata.uid
    kubelet.fail(name, NAMESPACE, "Evicted")

    def recreated():
        pods = namespace.list_namespaced_pod(NAMESPACE, field_selector=f"metadata.name={name}").items
        return pods and pods[0].metadata.uid != first_uid and pods[0].status.phase == "Running"

    wait_for(recreated, 20, "a new pod running")
    handle = wait_for(lambda: (h := backend.status(spec("phone4").id)).state == "running" and len(h.events) >= 2
                      and h, 10, "the device running with its events")  # fmt: skip
    assert "failed (Ready: Evicted" in handle.events[0] or "Evicted" in handle.events[0]
    assert "created again" in handle.events[-1]
    # kept in the cluster: a restarted orchestrator shows them too
    assert backend_of().status(spec("phone4").id).events == handle.events


def test_a_pod_the_api_server_rejects_is_a_clear_error_and_leaves_nothing(backend_of, namespace, chart_templates,
                                                                           tmp_path):  # fmt: skip
    pod = yaml.safe_load((chart_templates / "device-pod.yaml").read_text())
    [decoder] = [c for c in pod["spec"]["containers"] if c["name"] == "decoder"]
    decoder["resources"]["requests"]["cpu"] = "-1"  # a negative request: invalid
    bad = tmp_path / "bad-pod.yaml"
    bad.write_text(yaml.safe_dump(pod))
    backend = backend_of(pod_template=bad)
    with pytest.raises(StartError, match=r"refused its pod: 422 Invalid.*must be greater than or equal to 0"):
        backend.start_device(spec("phone5", "none"))
    assert not backend.list()
    assert not namespace.list_namespaced_config_map(NAMESPACE, label_selector=f"{objects.KIND_LABEL}=device").items


def test_an_unschedulable_device_is_refused_with_the_schedulers_reason(backend_of, namespace, chart_templates,
                                                                       tmp_path, settings_of):  # fmt: skip
    pod = yaml.safe_load((chart_templates / "device-pod.yaml").read_text())
    for container in pod["spec"]["containers"]:
        # What no node has and placement does not count (it sums CPU and memory): the scheduler has the last word.
        container["resources"] = {"requests": {"example.com/gpu": "1"}, "limits": {"example.com/gpu": "1"}}
    big = tmp_path / "gpu-pod.yaml"
    big.write_text(yaml.safe_dump(pod))
    backend = KubernetesBackend(settings_of(pod_template=big).model_copy(update={"start_timeout_s": 4.0}))
    try:
        with pytest.raises(StartError, match=r"not ready within 4 s: PodScheduled: 0/2 nodes are available.*"
                                             r"Insufficient example.com/gpu"):  # fmt: skip
            backend.start_device(spec("phone6", "none"))
        assert not backend.list()
    finally:
        backend.close()


def node_room(resource: str = "cpu_millicores") -> float | None:
    from prometheus_client import REGISTRY

    return REGISTRY.get_sample_value("arcoord_orchestrator_cluster_node_room",
                                     {"cluster": "default", "resource": resource})  # fmt: skip


def test_what_the_nodes_hold_refuses_a_device_before_any_pod_and_grows(backend_of, cluster, namespace,
                                                                        chart_templates, tmp_path):  # fmt: skip
    _, kubelet, _ = cluster
    backend = backend_of()  # one cluster, no configured capacity: its edge nodes alone bound it
    wait_for(lambda: node_room() == 4000 and node_room("nodes") == 1, 10, "the edge node's room read")
    assert node_room("memory_mebibytes") == 16384
    phones = [backend.start_device(spec(f"room{i}", "vio")) for i in range(4)]  # 850 m each: 3400 of 4000 m
    assert {p.placement.node for p in phones} == {"a-edge-0"}

    def refused(device: str) -> CapacityError:
        with pytest.raises(CapacityError) as caught:
            backend.start_device(spec(device, "vio"))
        assert not namespace.list_namespaced_config_map(NAMESPACE, label_selector=objects.selector(
            objects.device_labels(spec(device).id))).items  # nothing made for it
        return caught.value

    full = refused("room4")
    assert "default: full: 600 m CPU" in str(full) and "its schedulable nodes hold 4000 m" in str(full)
    assert full.retry_after_s == 30.0  # nodes come back; a device past a configured capacity is not asked again
    try:
        kubelet.add(NodeSpec("a-edge-1", {TIER_LABEL: "edge"}, cpu="2"))
        wait_for(lambda: node_room() == 6000, 10, "the new node counted")
        extra = backend.start_device(spec("room4", "vio"))
        assert extra.placement.node == "a-edge-1"  # the scheduler agrees: only the new node has room

        # 4.5 CPU a device: the two edge nodes hold 6 in all, but a pod goes on one node and neither holds it.
        pod = yaml.safe_load((chart_templates / "device-pod.yaml").read_text())
        for container in pod["spec"]["containers"]:
            container["resources"]["requests"]["cpu"] = "1500m"
        (tmp_path / "wide-pod.yaml").write_text(yaml.safe_dump(pod))
        wide = backend_of(pod_template=tmp_path / "wide-pod.yaml")
        with pytest.raises(CapacityError, match=r"default: no node: no schedulable node holds the pod alone \(the "
                                                r"largest holds 4000 m, 16384 MiB\)") as no_node:  # fmt: skip
            wide.start_device(spec("wide", "vio"))
        assert no_node.value.retry_after_s == 30.0
        assert not namespace.list_namespaced_config_map(NAMESPACE, label_selector=objects.selector(
            objects.device_labels(spec("wide").id))).items  # fmt: skip
        wide.close()

        namespace.patch_node("a-edge-1", {"spec": {"unschedulable": True}})  # cordoned: its room is gone again
        wait_for(lambda: node_room() == 4000, 10, "the cordoned node no longer counted")
        assert "its schedulable nodes hold 4000 m" in str(refused("room5"))
        for handle in [*phones, extra]:
            backend.stop_device(handle.id)
        wait_for(lambda: not namespace.list_namespaced_pod(NAMESPACE).items, 20, "every pod gone")
    finally:
        kubelet.remove("a-edge-1")
    wait_for(lambda: node_room("nodes") == 1, 10, "the node gone")


def test_other_workloads_on_a_node_take_its_room_from_placement(backend_of, namespace):
    from kubernetes import client

    backend = backend_of()  # one cluster, no configured capacity: the edge node's 4 CPU less what else runs there
    wait_for(lambda: node_room() == 4000, 10, "the edge node's room read")
    # Another team's pod in another namespace, which the real scheduler binds to the edge node (the stand-in
    # kubelet reports it running): 2.5 CPU and 1 GiB of the node are theirs.
    other = client.V1Pod(metadata=client.V1ObjectMeta(name="their-batch", namespace="default"), spec=client.V1PodSpec(
        automount_service_account_token=False, node_selector={TIER_LABEL: "edge"},
        init_containers=[client.V1Container(name="setup", image="busybox", resources=client.V1ResourceRequirements(
            requests={"cpu": "100m", "memory": "2Gi"}))],
        containers=[client.V1Container(name=n, image="busybox", resources=client.V1ResourceRequirements(
            requests={"cpu": "1250m", "memory": "512Mi"})) for n in ("a", "b")]))  # fmt: skip
    namespace.create_namespaced_pod("default", other)
    try:
        wait_for(lambda: node_room() == 1500, 10, "the other workload's requests taken from the node's room")
        assert node_room("memory_mebibytes") == 16384 - 2048  # its init container's 2 GiB, more than its containers'
        [view] = backend.clusters()
        assert view.others == (2500, 2048) and view.nodes == (1500, 14336, 1)
        first = backend.start_device(spec("beside1", "vio"))  # 850 m of the 1500 left
        assert first.placement.node == "a-edge-0"
        with pytest.raises(CapacityError, match=r"default: full: 650 m CPU.*beside other workloads' 2500 m, 2048 MiB"):
            backend.start_device(spec("beside2", "vio"))  # the scheduler could not bind it either: 650 m are free
        assert not namespace.list_namespaced_config_map(NAMESPACE, label_selector=objects.selector(
            objects.device_labels(spec("beside2").id))).items  # nothing made for it  # fmt: skip
    finally:
        namespace.delete_namespaced_pod("their-batch", "default")
    wait_for(lambda: node_room() == 4000, 10, "the node's room back once the other workload went")
    second = backend.start_device(spec("beside2", "vio"))
    assert second.placement.node == "a-edge-0" and backend.clusters()[0].others == (0, 0)
    for handle in (first, second):
        backend.stop_device(handle.id)
    wait_for(lambda: not namespace.list_namespaced_pod(NAMESPACE).items, 20, "every pod gone")


def test_a_device_needs_a_node_with_room_beside_the_pods_on_it(backend_of, cluster, namespace, chart_templates,
                                                                tmp_path):  # fmt: skip
    _, kubelet, _ = cluster
    pod = yaml.safe_load((chart_templates / "device-pod.yaml").read_text())
    for container in pod["spec"]["containers"]:
        container["resources"]["requests"]["cpu"] = "500m"  # 1.5 CPU a vio device (decoder, engine, selector)
    (tmp_path / "pod.yaml").write_text(yaml.safe_dump(pod))
    kubelet.add(NodeSpec("a-edge-1", {TIER_LABEL: "edge"}, cpu="4"))
    try:
        backend = backend_of(pod_template=tmp_path / "pod.yaml")
        wait_for(lambda: node_room() == 8000, 10, "both edge nodes counted")
        phones = [backend.start_device(spec(f"frag{i}", "vio")) for i in range(4)]
        # The real scheduler puts two on each node (three would not fit one): 5 CPU of 8 are taken, 3 are free in
        # all, but each node has 1 CPU left and the next device's pod needs 1.5 on one node.
        assert sorted(p.placement.node for p in phones) == ["a-edge-0", "a-edge-0", "a-edge-1", "a-edge-1"]
        no_room_left = r"default: no room: no schedulable node has room for the pod beside arcoord's pods on it"
        with pytest.raises(CapacityError, match=no_room_left + r" \(the roomiest has 1000 m") as no_room:
            backend.start_device(spec("frag4", "vio"))
        assert no_room.value.retry_after_s == 30.0
        assert not namespace.list_namespaced_config_map(NAMESPACE, label_selector=objects.selector(
            objects.device_labels(spec("frag4").id))).items  # refused before any pod, not left Pending  # fmt: skip
        backend.stop_device(phones[0].id)  # its node has room again: the next one goes there
        extra = backend.start_device(spec("frag4", "vio"))
        assert extra.placement.node == phones[0].placement.node
        for handle in [*phones[1:], extra]:
            backend.stop_device(handle.id)
        wait_for(lambda: not namespace.list_namespaced_pod(NAMESPACE).items, 20, "every pod gone")
    finally:
        kubelet.remove("a-edge-1")
    wait_for(lambda: node_room("nodes") == 1, 10, "the node gone")


def account_token(namespace, name: str, tmp_path, cluster_rules: list[dict] | None = None):
    """The token file of a new ServiceAccount ``name`` that may do what the backend does in the namespace, and
    ``cluster_rules`` cluster-wide (none: no ClusterRole)."""
    from kubernetes import client

    rbac = client.RbacAuthorizationV1Api(namespace.api_client)
    namespace.create_namespaced_service_account(NAMESPACE, {"metadata": {"name": name}})
    subjects = [{"kind": "ServiceAccount", "name": name, "namespace": NAMESPACE}]
    verbs = ["create", "delete", "get", "list", "patch"]
    rbac.create_namespaced_role(NAMESPACE, {"metadata": {"name": name}, "rules": [
        {"apiGroups": [""], "resources": ["configmaps", "pods"], "verbs": verbs}]})
    rbac.create_namespaced_role_binding(NAMESPACE, {"metadata": {"name": name}, "roleRef": {
        "apiGroup": "rbac.authorization.k8s.io", "kind": "Role", "name": name}, "subjects": subjects})  # fmt: skip
    if cluster_rules:
        rbac.create_cluster_role({"metadata": {"name": name}, "rules": cluster_rules})
        rbac.create_cluster_role_binding({"metadata": {"name": name}, "roleRef": {
            "apiGroup": "rbac.authorization.k8s.io", "kind": "ClusterRole", "name": name},
            "subjects": subjects})  # fmt: skip
    account = wait_service_account(namespace, name, NAMESPACE, token=True)
    token = tmp_path / f"{name}.token"
    secret = namespace.read_namespaced_secret(account.secrets[0].name, NAMESPACE)
    token.write_bytes(base64.b64decode(secret.data["token"]))
    return token


def test_without_the_right_to_list_nodes_the_configured_capacity_counts(settings_of, namespace, tmp_path, caplog):
    token = account_token(namespace, "no-nodes", tmp_path)
    with caplog.at_level(logging.WARNING, logger="arcoord.orchestrator.backends.kubernetes"):
        backend = KubernetesBackend(settings_of(token_file=token))
        try:
            handle = backend.start_device(spec("unbounded", "vio"))
            assert handle.placement.cluster == "default" and handle.placement.node == "a-edge-0"
            time.sleep(1.0)  # three watch intervals, each refused the nodes
            backend.stop_device(handle.id)
        finally:
            backend.close()
    warned = [r.getMessage() for r in caplog.records if "may not list its nodes" in r.getMessage()]
    assert len(warned) == 1 and "403" in warned[0] and "configured capacity only" in warned[0]
    wait_for(lambda: not namespace.list_namespaced_pod(NAMESPACE).items, 20, "every pod gone")


def test_without_the_right_to_list_pods_the_nodes_allocatable_counts(settings_of, namespace, tmp_path, caplog):
    from kubernetes import client

    # the chart's ClusterRole with orchestrator.countOtherWorkloads false: nodes, not every namespace's pods
    token = account_token(namespace, "no-pods", tmp_path, [{"apiGroups": [""], "resources": ["nodes"],
                                                            "verbs": ["list"]}])  # fmt: skip
    other = client.V1Pod(metadata=client.V1ObjectMeta(name="their-job", namespace="default"), spec=client.V1PodSpec(
        automount_service_account_token=False, node_selector={TIER_LABEL: "edge"},
        containers=[client.V1Container(name="a", image="busybox", resources=client.V1ResourceRequirements(
            requests={"cpu": "3", "memory": "1Gi"}))]))  # fmt: skip
    namespace.create_namespaced_pod("default", other)
    try:
        with caplog.at_level(logging.WARNING, logger="arcoord.orchestrator.backends.kubernetes"):
            backend = KubernetesBackend(settings_of(token_file=token))
            try:
                time.sleep(1.0)  # three watch intervals, each refused the pods
                [view] = backend.clusters()
                # the other workload's 3 CPU are not seen: the edge node's allocatable counts whole
                assert view.nodes == (4000, 16384, 1) and view.others is None
                handle = backend.start_device(spec("unlisted", "vio"))
                assert handle.placement.node == "a-edge-0"
                backend.stop_device(handle.id)
            finally:
                backend.close()
    finally:
        namespace.delete_namespaced_pod("their-job", "default")
    warned = [r.getMessage() for r in caplog.records if "may not list its pods" in r.getMessage()]
    assert len(warned) == 1 and "403" in warned[0] and "as if nothing else ran on them" in warned[0]
    assert not [r for r in caplog.records if "may not list its nodes" in r.getMessage()]
    wait_for(lambda: not namespace.list_namespaced_pod(NAMESPACE).items, 20, "every pod gone")


def test_a_space_gets_a_global_map_pod_on_a_claim_that_outlives_it(backend_of, namespace, chart_templates):
    backend = backend_of(globalmap_claim_template=chart_templates / "globalmap-pvc.yaml")
    # No storage provisioner runs here: a volume for the claim to bind to, as an administrator would provide.
    from kubernetes import client

    volume = client.V1PersistentVolume(
        metadata=client.V1ObjectMeta(name="map-volume"),
        spec=client.V1PersistentVolumeSpec(capacity={"storage": "10Gi"}, access_modes=["ReadWriteOnce"],
                                           host_path=client.V1HostPathVolumeSource(path="/tmp/arcoord-map")),
    )  # fmt: skip
    namespace.create_persistent_volume(volume)
    try:
        handle = backend.start_space(SpaceSpec("lab", 500, 3600.0, 8))
        assert handle.state == "running" and "persistentvolumeclaim/" in handle.store_path
        name = objects.object_name("ar-arcoord", "space", "lab")
        pod = stored_pod(namespace, name)
        [container] = pod["spec"]["containers"]
        env = {e["name"]: e for e in container["env"]}
        assert env["ARCOORD_SPACE"]["value"] == "lab" and env["ARCOORD_MAX_ANCHORS"]["value"] == "500"
        assert "secretKeyRef" in env["ARCOORD_STORE_KEY"]["valueFrom"]  # the chart's Secret, never the key itself
        claim = objects.claim_name("ar-arcoord", "lab")
        store = {v["name"]: v for v in pod["spec"]["volumes"]}["store"]
        assert store == {"name": "store", "persistentVolumeClaim": {"claimName": claim}}

        [recorded] = backend_of(globalmap_claim_template=chart_templates / "globalmap-pvc.yaml").recorded_spaces()
        assert recorded.spec == SpaceSpec("lab", 500, 3600.0, 8)

        backend.stop_space("lab")
        wait_for(lambda: not namespace.list_namespaced_pod(NAMESPACE, field_selector=f"metadata.name={name}").items,
                 20, "the global map pod gone")  # fmt: skip
        assert namespace.read_namespaced_persistent_volume_claim(claim, NAMESPACE)  # the store stays
        backend.erase_space("lab")
        wait_for(lambda: not namespace.list_namespaced_persistent_volume_claim(NAMESPACE).items, 20, "claim gone")
    finally:
        namespace.delete_persistent_volume("map-volume")


def test_check_device_refuses_an_engine_the_template_lacks(backend_of, chart_templates, tmp_path):
    pod = yaml.safe_load((chart_templates / "device-pod.yaml").read_text())
    pod["spec"]["containers"] = [c for c in pod["spec"]["containers"] if c["name"] != "engine-vio"]
    lacking = tmp_path / "no-vio.yaml"
    lacking.write_text(yaml.safe_dump(pod))
    backend = backend_of(pod_template=lacking)
    with pytest.raises(objects.TemplateError, match="no container for engine:vio"):
        backend.check_device(spec("phone7", "vio"))
    backend.check_device(spec("phone7", "orbslam3-mono"))


def test_services_are_read_from_container_states():
    pod = {"metadata": {}, "spec": {"containers": [
        {"name": "decoder", "env": [{"name": "ARCOORD_GRPC_PORT", "value": "7801"}]},
        {"name": "engine-vio", "env": [{"name": "ARCOORD_ENGINE", "value": "vio"},
                                       {"name": "ARCOORD_GRPC_PORT", "value": "7812"}]},
        {"name": "selector", "env": []}]},
        "status": {"phase": "Running", "podIP": "10.1.2.3", "containerStatuses": [
            {"name": "decoder", "ready": True, "restartCount": 0, "state": {"running": {}}},
            {"name": "engine-vio", "ready": False, "restartCount": 2,
             "state": {"waiting": {"reason": "CrashLoopBackOff"}}, "lastState": {"terminated": {"exitCode": 3}}}]}}
    decoder, vio, selector = objects.service_statuses(pod)  # fmt: skip
    assert (decoder.name, decoder.grpc, decoder.state) == ("decoder", "10.1.2.3:7801", ServiceState.SERVING)
    assert (vio.name, vio.state, vio.restarts, vio.exit_code) == ("engine:vio", ServiceState.RESTARTING, 2, 3)
    assert (selector.state, selector.grpc) == (ServiceState.STARTING, "")


def test_a_pods_bus_follows_the_bus():
    """tenant_bus: a plain bus drops the router and the bus volumes; an authenticated one points each container's
    volume at the tenant's Secret, drops those of containers the device does not run, and refuses a container
    without one. The router is no service of the device."""
    def volume(name: str) -> dict:
        return {"name": f"bus-{name}", "secret": {"secretName": "", "items": []}}

    def pod() -> dict:
        return {"metadata": {"name": "p"}, "spec": {
            "containers": [{"name": "router", "env": []}, {"name": "decoder", "volumeMounts": [
                {"name": "bus-decoder", "mountPath": objects.BUS_MOUNT}, {"name": "tmp", "mountPath": "/tmp"}]}],
            "volumes": [volume("router"), volume("decoder"), volume("engine-vio"), {"name": "tmp", "emptyDir": {}}]}}

    plain = objects.tenant_bus(pod(), None)["spec"]
    assert [c["name"] for c in plain["containers"]] == ["decoder"]
    assert [v["name"] for v in plain["volumes"]] == ["tmp"]
    assert plain["containers"][0]["volumeMounts"] == [{"name": "tmp", "mountPath": "/tmp"}]
    tls = objects.tenant_bus(pod(), "p")["spec"]
    assert [(v["name"], v.get("secret", {}).get("secretName")) for v in tls["volumes"]] == [
        ("bus-router", "p"), ("bus-decoder", "p"), ("tmp", None)]  # fmt: skip
    lacking = pod()
    lacking["spec"]["volumes"] = lacking["spec"]["volumes"][1:]
    with pytest.raises(objects.TemplateError, match="no bus volume for router"):
        objects.tenant_bus(lacking, "p")
    assert [s.name for s in objects.service_statuses(pod())] == ["decoder"]
    with pytest.raises(objects.TemplateError, match="ARCOORD_BUS__LISTEN"):
        objects.router_endpoints(pod())


def test_object_names_are_dns_labels_unique_per_id():
    long = "x" * 64
    names = {objects.object_name("ar-arcoord", "dev", s, d) for s, d in [("Lab", "a"), ("lab", "a"), ("lab", "A_"),
                                                                           (long, long)]}  # fmt: skip
    assert len(names) == 4
    for name in names:
        assert len(name) <= 63 and name == name.lower() and name[0].isalnum() and name[-1].isalnum()
    assert objects.device_labels(spec("-odd-").id).get(objects.DEVICE_LABEL) is None  # not a label value: hash only


def test_settings_paths_must_exist(settings_of, tmp_path):
    with pytest.raises(Exception, match="cannot read the pipeline pod template"):
        KubernetesBackend(settings_of(pod_template=Path(tmp_path / "missing.yaml")))


# -- the authenticated bus -------------------------------------------------------------------------------------


def secret_files(core, name: str, folder: Path) -> dict[str, bytes]:
    """The stored Secret ``name`` written to ``folder``, a file per key (as the pod's volumes mount its items)."""
    stored = core.read_namespaced_secret(name, NAMESPACE)
    folder.mkdir(parents=True, exist_ok=True)
    files = {key: base64.b64decode(value) for key, value in stored.data.items()}
    for key, data in files.items():
        (folder / key).write_bytes(data)
    return files


def test_on_an_authenticated_bus_each_pod_holds_its_tenants_router_and_certificates(backend_of, namespace,
                                                                                    tmp_path):  # fmt: skip
    """The backend issues every container of a device's pod (and of a space's global map pod) a certificate of its
    role into a Secret owned with the pod, and its router the tenant's rules; then, with real routers on loopback
    (no kubelet runs the pod's): the pod's router, run from that Secret, carries the gateway's video to the device's
    decoder and nothing of another device; the orchestrator's control calls check the pod's name; the Secret goes
    with the device."""
    import json
    import threading

    import grpc
    import zenoh

    from arcoord.common import busacl, keys
    from arcoord.common.bus import client_settings, open_router, open_session
    from arcoord.common.buspki import BusCA, common_name_of
    from arcoord.common.control import ControlServer, stats
    from arcoord.common.net import free_port
    from arcoord.common.settings import BusSettings

    ca = BusCA.create()
    ca.save(tmp_path / "ca")
    me = ca.issue(tmp_path / "orchestrator", busacl.ORCHESTRATOR)
    top = {"bus": BusSettings(connect="tls/ar-arcoord-zenoh:7447", **me.bus_fields()), "bus_pki_dir": tmp_path / "ca",
           "bus_tenant_routers": True}  # fmt: skip
    backend = backend_of(top)
    handle = backend.start_device(spec(preset="vio"))
    name = objects.object_name("ar-arcoord", "dev", "lab", "phone1")
    pod = stored_pod(namespace, name)
    assert [c["name"] for c in pod["spec"]["containers"]] == ["router", "decoder", "engine-vio", "selector"]
    volumes = {v["name"]: v for v in pod["spec"]["volumes"] if v["name"].startswith("bus-")}
    assert set(volumes) == {"bus-router", "bus-decoder", "bus-engine-vio", "bus-selector"}  # no unused engine's
    assert {v["secret"]["secretName"] for v in volumes.values()} == {name}
    files = secret_files(namespace, name, tmp_path / "pod")
    [owner] = namespace.read_namespaced_secret(name, NAMESPACE).metadata.owner_references
    assert owner.kind == "ConfigMap" and owner.uid == namespace.read_namespaced_config_map(name, NAMESPACE).metadata.uid
    roles = {"router": busacl.PIPELINE_ROUTER, "decoder": busacl.decoder_cn("lab", "phone1"),
             "engine-vio": busacl.engine_cn("lab", "phone1", "vio"),
             "selector": busacl.selector_cn("lab", "phone1")}  # fmt: skip
    assert set(files) == {"ca.pem", "router.json", *(f"{c}.{ext}" for c in roles for ext in ("pem", "key"))}
    for container, cn in roles.items():
        assert common_name_of(tmp_path / "pod" / f"{container}.pem") == cn
    config = json.loads(files["router.json"])
    assert config["listen"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert config["connect"]["endpoints"] == ["tls/ar-arcoord-zenoh:7447"]
    assert config["access_control"] == json.loads(json.dumps(busacl.device_router_acl("lab", "phone1", ["vio"])))
    assert handle.service("decoder").tls_name == name

    # The pod's router as its container would run it (the mount moved to a folder, its ports free ones) below a
    # shared router with the chart's rules, and the services' certificates from the Secret.
    shared_port, pod_port = free_port(), free_port()
    shared = ca.issue(tmp_path / "shared", busacl.SHARED_ROUTER)
    gateway = ca.issue(tmp_path / "gateway", busacl.GATEWAY)
    mount = tmp_path / "pod"
    (mount / "service.pem").write_bytes(files["router.pem"])
    (mount / "service.key").write_bytes(files["router.key"])
    text = files["router.json"].decode().replace(objects.BUS_MOUNT, str(mount))
    pod_config = json.loads(text.replace("tls/ar-arcoord-zenoh:7447", f"tls/localhost:{shared_port}")
                            .replace("tls/127.0.0.1:7447", f"tls/127.0.0.1:{pod_port}"))  # fmt: skip
    (tmp_path / "pod-router.json").write_text(json.dumps(pod_config))

    def service(container: str) -> dict:
        return {"tls_ca": str(mount / "ca.pem"), "tls_cert": str(mount / f"{container}.pem"),
                "tls_key": str(mount / f"{container}.key")}  # fmt: skip

    got = {"own": threading.Event(), "other": threading.Event()}
    with open_router(f"tls/127.0.0.1:{shared_port}", {"access_control": busacl.shared_router_acl()},
                     **shared.bus_fields()), \
            zenoh.open(zenoh.Config.from_file(str(tmp_path / "pod-router.json"))), \
            open_session(client_settings(f"tls/localhost:{shared_port}", **gateway.bus_fields())) as gw, \
            open_session(client_settings(f"tls/localhost:{pod_port}", **service("decoder"))) as decoder:  # fmt: skip
        decoder.declare_subscriber(keys.video("lab", "phone1"), lambda s: got["own"].set())
        decoder.declare_subscriber(keys.video("lab", "phone2"), lambda s: got["other"].set())
        for _ in range(50):
            gw.put(keys.video("lab", "phone1"), b"frame")
            gw.put(keys.video("lab", "phone2"), b"frame")
            if got["own"].wait(0.1):
                break
        time.sleep(0.3)
    assert got["own"].is_set(), "the device's video did not reach its decoder through the pod's router"
    assert not got["other"].is_set(), "a device's decoder read another device's video"

    # Control: the decoder's certificate names the pod, not an address the pod gets only once it runs.
    server = ControlServer("decoder", "lab", "phone1", host="127.0.0.2",
                           tls=BusSettings(connect="", **service("decoder")))  # fmt: skip
    try:
        assert stats(server.address, tls=backend._settings.bus, tls_name=name).device == "phone1"
        with pytest.raises(grpc.RpcError):
            stats(server.address, timeout_s=2.0, tls=backend._settings.bus)  # 127.0.0.2 is no name it holds
    finally:
        server.stop(0)

    # A space's global map pod: the space's router and rules.
    backend.start_space(SpaceSpec("lab", 100, 3600.0))
    map_name = objects.object_name("ar-arcoord", "space", "lab")
    assert [c["name"] for c in stored_pod(namespace, map_name)["spec"]["containers"]] == ["router", "globalmap"]
    map_files = secret_files(namespace, map_name, tmp_path / "map")
    assert common_name_of(tmp_path / "map" / "router.pem") == busacl.SPACE_ROUTER
    assert common_name_of(tmp_path / "map" / "globalmap.pem") == busacl.globalmap_cn("lab")
    assert json.loads(map_files["router.json"])["access_control"] == json.loads(
        json.dumps(busacl.space_router_acl("lab")))

    backend.stop_device(spec().id)
    wait_for(lambda: not namespace.list_namespaced_secret(NAMESPACE, field_selector=f"metadata.name={name}").items,
             20, "the device's bus Secret gone with its owner")  # fmt: skip


def test_a_bus_with_certificates_needs_the_tenants_routers(settings_of, namespace, tmp_path):
    from arcoord.common import busacl
    from arcoord.common.buspki import BusCA
    from arcoord.common.errors import OrchestratorError
    from arcoord.common.settings import BusSettings

    me = BusCA.create().issue(tmp_path, busacl.ORCHESTRATOR)
    with pytest.raises(OrchestratorError, match="ARCOORD_BUS_TENANT_ROUTERS"):
        KubernetesBackend(settings_of({"bus": BusSettings(connect="tls/r:7447", **me.bus_fields())}))
