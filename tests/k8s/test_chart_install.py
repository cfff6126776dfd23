"""``helm install`` against the real control plane, and the orchestrator the chart configures serving devices on it.

The chart is rendered by Helm for this cluster (Kubernetes 1.20.2), every manifest passes the API server's own
dry run, and the release installs. The orchestrator's pod is then run as its kubelet would run it: its process with
the container's env (secrets and the namespace resolved from the cluster), the chart ServiceAccount's token and the
pipeline ConfigMap's files where the pod would mount them. What differs, since no container runtime runs here: the
API server is reached at 127.0.0.1 (KUBERNETES_SERVICE_HOST), the bus is a Zenoh router of this test run with the
chart's router configuration and the certificates of the chart's bus Secret as the cluster stores it, files are in
folders of the test where the pod would mount them, and the ports are free ones. The pods it creates are reported
running by the kubelet stand-in.
"""

from __future__ import annotations

import base64
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
import yaml

from arcoord.common.net import free_port
from arcoord.orchestrator.backends import kubeobjects as objects
from arcoord.orchestrator.kubetesting import container_env, wait_service_account
from arcoord.orchestrator.testing import wait_for
from tests.k8s.conftest import CHART, NAMESPACE, RELEASE_VALUES, TIERED

CALIBRATION = {"camera": {"width": 640, "height": 480, "fu": 458.0, "fv": 457.0, "cu": 320.0, "cv": 240.0},
               "imu": {"rate_hz": 200.0}}  # fmt: skip


def dry_run(api, doc: dict, namespace: str):
    """Create ``doc`` with dryRun=All: the API server validates and admits it, and stores nothing."""
    from kubernetes.dynamic import DynamicClient

    resource = DynamicClient(api).resources.get(api_version=doc["apiVersion"], kind=doc["kind"])
    return resource.create(body=doc, namespace=namespace if resource.namespaced else None, dry_run="All")


@pytest.fixture(scope="module")
def installed(cluster):
    """The chart installed as release ``ar`` (every manifest first through the API server's dry run)."""
    import helm_python as helm
    from kubernetes import client

    plane, _, api = cluster
    core = client.CoreV1Api(api)
    core.create_namespace(client.V1Namespace(metadata=client.V1ObjectMeta(name=NAMESPACE)))
    values = {**RELEASE_VALUES, **TIERED}
    with helm.Config(kubeconfig_path=str(plane.kubeconfig()), namespace=NAMESPACE) as config, \
            helm.Chart.load(CHART) as chart:  # fmt: skip
        rendered = config.install(chart, "ar", values, namespace=NAMESPACE, dry_run="server")
        docs = [d for d in yaml.safe_load_all(rendered["manifest"]) if d]
        for doc in docs:
            dry_run(api, doc, NAMESPACE)
        release = config.install(chart, "ar", values, namespace=NAMESPACE)
    assert release["status"] == "deployed", release
    return docs


def test_every_rendered_manifest_passes_the_api_servers_dry_run(installed):
    kinds = sorted({d["kind"] for d in installed})
    assert {"Deployment", "ConfigMap", "Role", "RoleBinding", "ClusterRole", "ClusterRoleBinding", "ServiceAccount",
            "Secret", "Service", "NetworkPolicy", "PodDisruptionBudget"} <= set(kinds), kinds  # fmt: skip
    [pdb] = {d["apiVersion"] for d in installed if d["kind"] == "PodDisruptionBudget"}
    assert pdb == "policy/v1beta1"  # what 1.20 serves


def test_a_manifest_the_api_server_rejects_is_a_clear_error(cluster, installed):
    from kubernetes.client import ApiException

    _, _, api = cluster
    [deployment] = [d for d in installed if d["kind"] == "Deployment" and d["metadata"]["name"] == "ar-arcoord-gateway"]
    broken = yaml.safe_load(yaml.safe_dump(deployment))
    broken["metadata"]["name"] = "ar-arcoord-broken"
    broken["spec"]["template"]["spec"]["containers"][0]["resources"] = {"requests": {"cpu": "-1"}}
    with pytest.raises(ApiException) as rejected:
        dry_run(api, broken, NAMESPACE)
    assert rejected.value.status == 422 and "must be greater than or equal to 0" in rejected.value.body


def service_account_dir(core, tmp_path, name: str = "ar-arcoord-orchestrator"):
    """The chart ServiceAccount's token and CA as its pod would have them mounted."""
    account = wait_service_account(core, name, NAMESPACE, token=True)
    secret = core.read_namespaced_secret(account.secrets[0].name, NAMESPACE)
    folder = tmp_path / "serviceaccount"
    folder.mkdir(exist_ok=True)
    for key in ("token", "ca.crt"):
        (folder / key).write_bytes(base64.b64decode(secret.data[key]))
    return folder


def test_the_chart_role_allows_what_the_backend_does_and_nothing_else(cluster, installed, tmp_path):
    from kubernetes import client

    plane, _, api = cluster
    folder = service_account_dir(client.CoreV1Api(api), tmp_path)
    conf = client.Configuration(host=plane.url, api_key={"authorization": (folder / "token").read_text()},
                                api_key_prefix={"authorization": "Bearer"})  # fmt: skip
    conf.ssl_ca_cert = str(folder / "ca.crt")
    with client.ApiClient(conf) as scoped:
        core, apps = client.CoreV1Api(scoped), client.AppsV1Api(scoped)
        core.list_namespaced_pod(NAMESPACE)
        core.list_namespaced_config_map(NAMESPACE)
        assert core.list_node().items  # what placement reads, and no more of the nodes or other namespaces' pods:
        core.list_pod_for_all_namespaces(field_selector="spec.nodeName!=")
        node = core.api_client.sanitize_for_serialization(core.list_node().items[0])["metadata"]["name"]
        for forbidden in (lambda: core.list_namespaced_secret(NAMESPACE),
                          lambda: core.read_namespaced_secret("ar-arcoord-bus", NAMESPACE),  # it may create, not read
                          lambda: core.read_namespaced_pod("theirs", "default"),
                          lambda: core.delete_collection_namespaced_pod("default"),
                          lambda: core.create_namespaced_pod("default", {"metadata": {"name": "x"}, "spec": {
                              "containers": [{"name": "x", "image": "x"}]}}),
                          lambda: apps.list_namespaced_deployment(NAMESPACE), lambda: core.read_node(node),
                          lambda: core.patch_node(node, {"spec": {"unschedulable": True}}),
                          lambda: core.delete_node(node),
                          lambda: core.delete_namespaced_service("ar-arcoord-gateway", NAMESPACE)):  # fmt: skip
            with pytest.raises(client.ApiException) as refused:
                forbidden()
            assert refused.value.status == 403


def mounted_secret(core, name: str, items: dict[str, str], folder) -> object:
    """The keys ``items`` (key -> file name) of the stored Secret ``name`` in ``folder``, as its volume mounts them."""
    data = core.read_namespaced_secret(name, NAMESPACE).data
    folder.mkdir(parents=True, exist_ok=True)
    for key, file in items.items():
        (folder / file).write_bytes(base64.b64decode(data[key]))
    return folder


def bus_mount(core, role: str, folder):
    """A role's bus volume of the chart (its Secret's CA certificate, and its own certificate and key)."""
    return mounted_secret(core, "ar-arcoord-bus", {"ca.pem": "ca.pem", f"{role}.pem": "service.pem",
                                                   f"{role}.key": "service.key"}, folder)  # fmt: skip


@pytest.fixture
def chart_router(cluster, installed, tmp_path):
    """The chart's shared router (its rendered ConfigMap, the installed bus Secret's certificates) on a free port of
    127.0.0.1 (a name its certificate holds); yields its endpoint."""
    import zenoh
    from kubernetes import client

    _, _, api = cluster
    mount = bus_mount(client.CoreV1Api(api), "router", tmp_path / "router-bus")
    [config_map] = [d for d in installed if (d["kind"], d["metadata"]["name"]) == ("ConfigMap", "ar-arcoord-zenoh")]
    config = zenoh.Config.from_json5(config_map["data"]["router.json5"].replace("/run/arcoord/bus", str(mount)))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    config.insert_json5("listen/endpoints", f'["{endpoint}"]')
    config.insert_json5("plugins", "{}")
    with zenoh.open(config):
        yield endpoint


def orchestrator_env(core, deployment: dict, templates, account, router: str, api_port: int, plane,
                     folder) -> dict:  # fmt: skip
    """The orchestrator container's env as its kubelet would give it, with this test's differences (module doc)."""
    [container] = deployment["spec"]["template"]["spec"]["containers"]

    def secret_value(name: str, key: str) -> str:
        return base64.b64decode(core.read_namespaced_secret(name, NAMESPACE).data[key]).decode()

    env = container_env(container, secret_value, NAMESPACE)
    mounts = {"/etc/arcoord/pipeline": templates, "/run/arcoord/bus-ca": mounted_secret(
        core, "ar-arcoord-bus", {"ca.pem": "ca.pem", "ca.key": "ca.key"}, folder / "bus-ca"),
              "/run/arcoord/bus": bus_mount(core, "orchestrator", folder / "bus")}  # fmt: skip
    for name, value in env.items():
        for mount, there in mounts.items():
            if value == mount or value.startswith(mount + "/"):
                env[name] = str(there) + value.removeprefix(mount)
                break
    env.update(ARCOORD_KUBERNETES__SERVICE_ACCOUNT_DIR=str(account), KUBERNETES_SERVICE_HOST="127.0.0.1",
               KUBERNETES_SERVICE_PORT=str(plane.port), ARCOORD_BUS__CONNECT=router, ARCOORD_API_PORT=str(api_port),
               ARCOORD_METRICS_PORT="0", ARCOORD_HOST="127.0.0.1")  # fmt: skip
    return env


def start_orchestrator(env: dict, log_path) -> subprocess.Popen:
    log = open(log_path, "ab")
    process = subprocess.Popen([sys.executable, "-m", "arcoord.orchestrator"], env={**os.environ, **env}, stdout=log,
                               stderr=subprocess.STDOUT)  # fmt: skip
    url = f"http://127.0.0.1:{env['ARCOORD_API_PORT']}/healthz"

    def healthy():
        assert process.poll() is None, open(log_path).read()[-3000:]
        try:
            return httpx.get(url, timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(healthy, 60, "the orchestrator healthy")
    return process


def test_the_orchestrator_the_chart_configures_serves_devices_and_survives_a_restart(
    cluster, installed, chart_templates, chart_router, tmp_path
):
    from kubernetes import client

    plane, _, api = cluster
    core = client.CoreV1Api(api)
    # No storage provisioner runs here: a volume for the space's claim, as an administrator would provide.
    core.create_persistent_volume(client.V1PersistentVolume(
        metadata=client.V1ObjectMeta(name="install-map"), spec=client.V1PersistentVolumeSpec(
            capacity={"storage": "10Gi"}, access_modes=["ReadWriteOnce"],
            host_path=client.V1HostPathVolumeSource(path="/tmp/arcoord-install-map"))))  # fmt: skip
    wanted = ("Deployment", "ar-arcoord-orchestrator")
    [deployment] = [d for d in installed if (d["kind"], d["metadata"]["name"]) == wanted]
    port = free_port()
    env = orchestrator_env(core, deployment, chart_templates, service_account_dir(core, tmp_path), chart_router, port,
                           plane, tmp_path)  # fmt: skip
    assert env["ARCOORD_BACKEND"] == "kubernetes"
    assert env["ARCOORD_BUS_TENANT_ROUTERS"] == "true"  # on the chart's authenticated bus (bus.tls)
    log_path = tmp_path / "orchestrator.log"
    process = start_orchestrator(env, log_path)
    headers = {"Authorization": f"Bearer {env['ARCOORD_ADMIN_TOKEN']}"}
    body = {"space": "lab", "device": "phone1", "calibration": CALIBRATION, "engines": "vio",
            "video": {"width": 640, "height": 480, "rate_hz": 30.0}}  # fmt: skip
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers, timeout=90) as http:
            started = time.monotonic()
            reply = http.post("/v1/devices", json=body)
            assert reply.status_code == 202, reply.text
            session_id = reply.json()["session_id"]
            own = {"Authorization": f"Bearer {reply.json()['token']}"}  # the device polls with its own token
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=own, timeout=10) as phone:
                device = wait_for(lambda: (d := phone.get(reply.json()["status_url"]).json())["state"] != "starting"
                                  and d, 60, "the device started")  # fmt: skip
            register_s = time.monotonic() - started
            assert device["state"] == "running", device
            print(f"register to running (its space's global map pod, then its pod bound and ready): "
                  f"{register_s * 1000:.0f} ms")
            assert device["placement"]["cluster"] == "default" and device["placement"]["node"] == "a-edge-0"
            assert [s["name"] for s in device["services"]] == ["decoder", "engine:vio", "selector"]
            name = objects.object_name("ar-arcoord", "dev", "lab", "phone1")
            stored = core.read_namespaced_pod(name, NAMESPACE)
            assert stored.spec.node_name == "a-edge-0"
            # its own router first, and its certificates in a Secret of its name the orchestrator issued
            assert [c.name for c in stored.spec.containers] == ["router", "decoder", "engine-vio", "selector"]
            assert "router.json" in core.read_namespaced_secret(name, NAMESPACE).data
            space = http.get("/v1/spaces/lab").json()
            assert space["globalmap"]["state"] == "serving", space
            # The ClusterRole lets it read the edge tier's one node and the pods bound to it: placement counts what
            # the node holds less what the chart's other pods there (its router, its gateway) request.
            others = {"cpu_m": 0, "memory_mib": 0}
            for bound in core.list_pod_for_all_namespaces(field_selector="spec.nodeName=a-edge-0").items:
                if (bound.metadata.labels or {}).get(objects.MANAGED_BY) != objects.MANAGER:
                    for c in bound.spec.containers:
                        requests = (c.resources.requests if c.resources else None) or {}
                        others["cpu_m"] += objects.cpu_millicores(requests.get("cpu", "0"))
                        others["memory_mib"] += objects.memory_mebibytes(requests.get("memory", "0"))
            assert others["cpu_m"] > 0, others
            where = wait_for(lambda: (w := http.get("/v1/clusters").json()[0])["nodes"]["other_workloads"] == others
                             and w, 10, "the other pods counted")  # fmt: skip
            assert where["name"] == "default" and where["reachable"] and where["capacity"] is None, where
            room = {"cpu_m": 4000 - others["cpu_m"], "memory_mib": 16384 - others["memory_mib"]}
            assert where["nodes"] == {**room, "count": 1, "other_workloads": others}, where
            requested = where["requested"]
            assert (requested["devices"], requested["globalmaps"]) == (1, 1), where
            assert where["free"] == {"cpu_m": room["cpu_m"] - requested["cpu_m"],
                                     "memory_mib": room["memory_mib"] - requested["memory_mib"]}  # fmt: skip
            print(f"/v1/clusters: {where}")

            process.send_signal(signal.SIGKILL)  # the orchestrator dies mid-way; its pods stay
            process.wait()
            process = start_orchestrator(env, log_path)
            device = http.get("/v1/devices/lab/phone1").json()
            assert device["session_id"] == session_id and device["state"] == "running", device
            assert http.get("/v1/spaces/lab").status_code == 200

            assert http.delete("/v1/devices/lab/phone1").status_code in (200, 204)
            wait_for(lambda: not core.list_namespaced_pod(NAMESPACE, field_selector=f"metadata.name={name}").items,
                     20, "the device's pod gone")  # fmt: skip
            assert http.delete("/v1/spaces/lab").status_code in (200, 204)
            wait_for(lambda: not core.list_namespaced_persistent_volume_claim(NAMESPACE).items, 20, "the claim gone")
    finally:
        process.terminate()
        process.wait(10)
        core.delete_persistent_volume("install-map")
    assert "Traceback" not in log_path.read_text(), log_path.read_text()[-3000:]
