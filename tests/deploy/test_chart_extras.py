"""The chart's finish: its values schema, the edge and cloud profiles, NetworkPolicies, PodDisruptionBudgets, the
ServiceMonitor, the Ingress, and `make images` with the shared base image. Offline, like test_helm.py: Helm's own SDK
(helm-python-sdk) renders, kubernetes-validate checks what Kubernetes would accept."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import helm_python as helm
import kubernetes_validate
import pytest
import yaml
from helm_python import _native

REPO = Path(__file__).resolve().parents[2]
CHART = REPO / "helm" / "arcoord"
VALUES = {"gateway": {"publicHost": "ar.example.com"}}
NEWEST = kubernetes_validate.utils.latest_version() + ".0"
PROFILES = ("edge", "cloud")
# The sections the chart's kubernetes backend work still extends: open to new keys in the schema.
OPEN_SECTIONS = {"orchestrator", "globalmap", "pipeline"}
# Where a parent chart's globals may add keys (a subchart's `global` is the parent's too).
OPEN_ON_PURPOSE = {"global", "podSecurityContext", "containerSecurityContext"}


def merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def render(values: dict | None = None, *, kube_version: str | None = None, api_versions: list[str] | None = None):
    """{template path: text} of release "ar" in namespace "arns"; kube_version and api_versions are those of `helm
    template --kube-version/--api-versions`. helm-python-sdk 0.2.2's Chart.render does not pass them on, its C
    library's helm_render takes them: called directly."""
    options = {"name": "ar", "namespace": "arns", "is_install": True}
    if kube_version:
        options["kube_version"] = kube_version
    if api_versions:
        options["api_versions"] = api_versions
    with helm.Chart.load(CHART) as chart:
        text = _native.call_string(
            "helm_render", chart._raw(), json.dumps(merge(VALUES, values or {})), json.dumps(options)
        )
    return json.loads(text)


def manifests(values: dict | None = None, **capabilities) -> list[dict]:
    docs = []
    for path, text in sorted(render(values, **capabilities).items()):
        if path.endswith(".yaml"):
            docs += [d for d in yaml.safe_load_all(text) if d]
    return docs


def of_kind(docs: list[dict], kind: str) -> dict[str, dict]:
    return {d["metadata"]["name"]: d for d in docs if d["kind"] == kind}


def pod_templates(docs: list[dict]) -> dict[str, dict]:
    """Every pod the release runs, as {name: {"labels", "spec"}}: the workloads' templates and the pods the
    orchestrator creates from the ConfigMaps' templates (a device's pipeline, a space's global map)."""
    pods = {}
    for name, workload in {**of_kind(docs, "Deployment"), **of_kind(docs, "StatefulSet")}.items():
        template = workload["spec"]["template"]
        pods[name] = {"labels": template["metadata"]["labels"], "spec": template["spec"]}
    for name, config in of_kind(docs, "ConfigMap").items():
        for key, text in config.get("data", {}).items():
            doc = yaml.safe_load(text) if key.endswith(".yaml") else None
            if isinstance(doc, dict) and doc.get("kind") == "Pod":
                pods[f"{name}/{key}"] = {"labels": doc["metadata"]["labels"], "spec": doc["spec"]}
    return pods


def selects(selector: dict, labels: dict) -> bool:
    assert set(selector) <= {"matchLabels"}, f"only matchLabels are checked here: {selector}"
    return selector.get("matchLabels", {}).items() <= labels.items()


def selected(selector: dict, pods: dict[str, dict]) -> dict[str, dict]:
    return {name: pod for name, pod in pods.items() if selects(selector, pod["labels"])}


def container_ports(pods: dict[str, dict]) -> list[dict]:
    return [p for pod in pods.values() for c in pod["spec"]["containers"] for p in c.get("ports", [])]


def validate(docs: list[dict], version: str = NEWEST) -> None:
    for doc in docs:
        kubernetes_validate.validate(doc, version, strict=True)


def chart_values() -> dict:
    with helm.Chart.load(CHART) as chart:
        return chart.values


def schema() -> dict:
    return json.loads((CHART / "values.schema.json").read_text())


# --- values.schema.json ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "values, refusal",
    [
        ({"gatway": {"replicas": 2}}, "additional properties 'gatway' not allowed"),
        ({"gateway": {"udpport": 7600}}, "additional properties 'udpport' not allowed"),
        ({"gateway": {"udpPort": "7600"}}, "at '/gateway/udpPort': got string, want integer"),
        ({"zenoh": {"port": 70000}}, "at '/zenoh/port'"),
        ({"gateway": {"tier": "fog"}}, "at '/gateway/tier'"),
        ({"global": {"imagePullPolicy": "Sometimes"}}, "at '/global/imagePullPolicy'"),
        ({"gateway": {"service": {"type": "ExternalName"}}}, "at '/gateway/service/type'"),
        ({"networkPolicy": {"enabeld": False}}, "additional properties 'enabeld' not allowed"),
        ({"podDisruptionBudget": {"gateway": {"minAvailable": "half"}}}, "at '/podDisruptionBudget/gateway"),
        ({"orchestrator": {"apiPort": "7700"}}, "at '/orchestrator/apiPort': got string, want integer"),
        ({"pipeline": {"engines": [{"name": "vio", "image": {"repository": "arcoord/engine-vio"}}]}}, "grpcPort"),
    ],
)
def test_the_schema_refuses_typos_and_wrong_types(values, refusal):
    with pytest.raises(helm.HelmValuesError, match=re.escape(refusal)):
        render(values)


def test_sections_still_growing_admit_new_keys():
    """orchestrator, globalmap and pipeline are typed but open: keys the kubernetes backend adds render before the
    schema names them."""
    for section in sorted(OPEN_SECTIONS):
        render({section: {"aKeyNotYetInTheSchema": 1}})


def _schema_node(node: dict, root: dict) -> dict:
    while "$ref" in node:
        node = root["definitions"][node["$ref"].rpartition("/")[2]]
    return node


def _unknown_keys(value, node: dict, root: dict, path: str) -> list[str]:
    node = _schema_node(node, root)
    found = []
    if isinstance(value, dict):
        properties, extra = node.get("properties", {}), node.get("additionalProperties")
        for key, item in value.items():
            if key in properties:
                found += _unknown_keys(item, properties[key], root, f"{path}.{key}")
            elif isinstance(extra, dict):
                found += _unknown_keys(item, extra, root, f"{path}.{key}")
            elif node.get("type") == "object" and not properties and extra is None:
                continue  # a Kubernetes object passed through (a securityContext, a selector, a peer)
            else:
                found.append(f"{path}.{key}".lstrip("."))
    elif isinstance(value, list) and "items" in node:
        for i, item in enumerate(value):
            found += _unknown_keys(item, node["items"], root, f"{path}[{i}]")
    return found


def test_the_schema_names_every_value():
    """Every key of values.yaml has its place in the schema (the open sections' too: the schema types them), the
    top level and every section but the open ones refuse other keys, and the defaults pass."""
    root = schema()
    assert root["$schema"] == "http://json-schema.org/draft-07/schema#"
    values = chart_values()
    assert not _unknown_keys(values, root, root, ""), "values without a schema entry"
    assert root["additionalProperties"] is False
    for section in values:
        node = _schema_node(root["properties"][section], root)
        if section in OPEN_SECTIONS | OPEN_ON_PURPOSE:
            assert "additionalProperties" not in node, section
        else:
            assert node["additionalProperties"] is False, section
    with helm.Chart.load(CHART) as chart:
        chart.validate_schema(merge(values, VALUES))


# --- profiles -------------------------------------------------------------------------------------------------


def _profile(name: str) -> dict:
    return yaml.safe_load((CHART / f"values-{name}.yaml").read_text())


@pytest.mark.parametrize("name", PROFILES)
def test_profiles_render_and_validate(name):
    """helm install -f values-<profile>.yaml: lints clean, every manifest and pod template is valid Kubernetes
    (strict, the newest version), and the profile sets only keys the schema names, in the open sections too (a
    misspelt key there would pass helm and change nothing)."""
    profile = _profile(name)
    assert (CHART / f"values-{name}.yaml").read_text().startswith("#"), "a profile says what it is for"
    root = schema()
    assert not _unknown_keys(profile, root, root, ""), "keys the chart does not know"
    report = helm.lint(CHART, merge(profile, VALUES), strict=True)
    assert not report["errors"] and not [m for m in report["messages"] if m["severity"] >= 2], report
    docs = manifests(profile)
    validate(docs)
    for pod_name, pod in pod_templates(docs).items():
        validate([{"apiVersion": "v1", "kind": "Pod", "metadata": {"name": "p", "labels": pod["labels"]},
                   "spec": pod["spec"]}])


def test_the_profiles_differ_where_edge_and_cloud_do():
    """Edge: one gateway and fewer devices than the defaults, smaller requests; the real-time path on the edge
    nodes. Cloud: more gateways (kept through drains), more devices, the edge pool's taint tolerated on the real-time
    path and the orchestrator on the cloud nodes."""
    defaults = chart_values()
    edge_docs, cloud_docs = (manifests(_profile(name)) for name in PROFILES)
    edge, cloud = pod_templates(edge_docs), pod_templates(cloud_docs)
    assert of_kind(edge_docs, "Deployment")["ar-arcoord-gateway"]["spec"]["replicas"] == 1
    assert of_kind(cloud_docs, "Deployment")["ar-arcoord-gateway"]["spec"]["replicas"] == 2
    assert _profile("edge")["orchestrator"]["maxDevices"] < defaults["orchestrator"]["maxDevices"]
    assert _profile("cloud")["orchestrator"]["maxDevices"] > defaults["orchestrator"]["maxDevices"]
    assert of_kind(cloud_docs, "PodDisruptionBudget")["ar-arcoord-gateway"]["spec"] == {
        "minAvailable": 1,
        "selector": of_kind(cloud_docs, "Deployment")["ar-arcoord-gateway"]["spec"]["selector"],
    }

    def cpu_millis(quantity: str) -> float:
        return float(quantity[:-1]) if quantity.endswith("m") else float(quantity) * 1000

    edge_cpu, cloud_cpu = (p["ar-arcoord-gateway"]["spec"]["containers"][0]["resources"]["requests"]["cpu"]
                           for p in (edge, cloud))
    default_cpu = defaults["gateway"]["resources"]["requests"]["cpu"]
    assert cpu_millis(edge_cpu) < cpu_millis(default_cpu) < cpu_millis(cloud_cpu)
    for pods in (edge, cloud):
        for name in ("ar-arcoord-gateway", "ar-arcoord-zenoh", "ar-arcoord-pipeline/device-pod.yaml"):
            assert pods[name]["spec"]["nodeSelector"] == {"arcoord.io/tier": "edge"}, name
    assert "nodeSelector" not in edge["ar-arcoord-orchestrator"]["spec"]  # no cloud nodes at the venue
    assert cloud["ar-arcoord-orchestrator"]["spec"]["nodeSelector"] == {"arcoord.io/tier": "cloud"}
    for name in ("ar-arcoord-gateway", "ar-arcoord-pipeline/device-pod.yaml"):
        assert cloud[name]["spec"]["tolerations"][0]["key"] == "arcoord.io/tier", name


# --- NetworkPolicies ------------------------------------------------------------------------------------------


def _policies(values: dict | None = None) -> tuple[dict[str, dict], dict[str, dict]]:
    docs = manifests(values)
    return of_kind(docs, "NetworkPolicy"), pod_templates(docs)


def test_network_policies_select_the_pods_and_name_their_ports():
    """Each policy selects pods the release runs (a pipeline or global map pod from the orchestrator's templates
    included), each peer's podSelector matches pods too, and each port a rule opens is one the target containers
    expose: by name on ingress, by number on egress (towards the destination's containers)."""
    policies, pods = _policies()
    assert policies
    validate(list(policies.values()))
    for name, policy in policies.items():
        spec = policy["spec"]
        targets = selected(spec["podSelector"], pods)
        assert targets, f"{name} selects no pod"
        target_names = {p["name"] for p in container_ports(targets)}
        for rule in spec.get("ingress", []):
            for peer in rule.get("from", []):
                if "podSelector" in peer:
                    assert selected(peer["podSelector"], pods), f"{name}: {peer} is no pod of the release"
            for port in rule.get("ports", []):
                assert port["port"] in target_names, f"{name}: no container of {sorted(targets)} names {port}"
        for rule in spec.get("egress", []):
            destinations = {}
            for peer in rule.get("to", []):
                if "podSelector" in peer:
                    found = selected(peer["podSelector"], pods)
                    assert found, f"{name}: {peer} is no pod of the release"
                    destinations.update(found)
            if destinations:
                numbers = {(p["containerPort"], p.get("protocol", "TCP")) for p in container_ports(destinations)}
                for port in rule["ports"]:
                    assert (port["port"], port["protocol"]) in numbers, f"{name}: {port} not on {sorted(destinations)}"


def _component(component: str) -> dict:
    return {"matchLabels": {"app.kubernetes.io/name": "arcoord", "app.kubernetes.io/instance": "ar",
                            "app.kubernetes.io/component": component}}


def _ingress_ports(policy: dict, peer=None) -> set:
    """The ports the policy opens to ``peer`` (None: to anyone, a rule without from)."""
    opened = set()
    for rule in policy["spec"].get("ingress", []):
        sources = rule.get("from")
        if (peer is None and not sources) or (peer is not None and sources and peer in sources):
            opened |= {p["port"] for p in rule["ports"]}
    return opened


def test_each_component_is_reached_only_as_it_needs():
    policies, pods = _policies()
    monitoring = chart_values()["networkPolicy"]["metricsFrom"][0]
    release = {"matchLabels": {"app.kubernetes.io/name": "arcoord", "app.kubernetes.io/instance": "ar"}}
    orchestrator = {"podSelector": _component("orchestrator")}

    deny = policies["ar-arcoord-default-deny"]["spec"]
    assert deny["podSelector"] == release and set(deny["policyTypes"]) == {"Ingress", "Egress"}
    assert "ingress" not in deny and "egress" not in deny
    assert set(selected(deny["podSelector"], pods)) == set(pods), "the default deny covers every pod"

    by_target = {
        p["spec"]["podSelector"]["matchLabels"].get("app.kubernetes.io/component"): p for p in policies.values()
    }
    assert _ingress_ports(by_target["gateway"]) == {"udp", "http"}
    assert _ingress_ports(by_target["orchestrator"]) == {"api"}
    for component in ("zenoh", "pipeline", "globalmap"):
        assert _ingress_ports(by_target[component]) == set(), f"{component} is open to anyone"
    assert _ingress_ports(by_target["zenoh"], {"podSelector": release}) == {"zenoh"}
    pipeline_grpc = {p["name"] for p in container_ports(selected(_component("pipeline"), pods))
                     if p["name"].startswith("grpc-")}
    assert _ingress_ports(by_target["pipeline"], orchestrator) == pipeline_grpc
    assert _ingress_ports(by_target["globalmap"], orchestrator) == {"grpc"}
    for component in ("gateway", "orchestrator", "globalmap"):
        assert _ingress_ports(by_target[component], monitoring) == {"metrics"}, component
    pipeline_metrics = {p["name"] for p in container_ports(selected(_component("pipeline"), pods))
                        if p["name"].startswith("metrics-")}
    assert _ingress_ports(by_target["pipeline"], monitoring) == pipeline_metrics

    egress = policies["ar-arcoord-egress"]["spec"]
    assert egress["podSelector"] == release
    rules = {json.dumps(r.get("to", []), sort_keys=True): {(p["protocol"], p["port"]) for p in r["ports"]}
             for r in egress["egress"]}
    assert rules["[]"] == {("UDP", 53), ("TCP", 53)}, "DNS anywhere (no peers given)"
    assert rules[json.dumps([{"podSelector": _component("zenoh")}], sort_keys=True)] == {("TCP", 7447)}
    api_rules = [r for r in by_target["orchestrator"]["spec"]["egress"] if any("ipBlock" in p for p in r["to"])]
    assert [{p["port"] for p in r["ports"]} for r in api_rules] == [{443, 6443}]
    assert [p["ipBlock"]["cidr"] for p in api_rules[0]["to"]] == ["0.0.0.0/0"]
    for name, policy in policies.items():
        if name != "ar-arcoord-orchestrator":
            assert not any("ipBlock" in p for r in policy["spec"].get("egress", []) for p in r.get("to", [])), name


def test_network_policy_values():
    """Off; egress left open; the metrics scrapers replaced (and [] opens no metrics port to anyone); DNS peers;
    the Kubernetes API's addresses; extra egress rules."""
    assert not _policies({"networkPolicy": {"enabled": False}})[0]
    open_egress, _ = _policies({"networkPolicy": {"restrictEgress": False}})
    assert all("Egress" not in p["spec"]["policyTypes"] and "egress" not in p["spec"] for p in open_egress.values())
    nobody, _ = _policies({"networkPolicy": {"metricsFrom": []}})
    for policy in nobody.values():
        for rule in policy["spec"].get("ingress", []):
            assert not any(str(p["port"]).startswith("metrics") for p in rule["ports"]), policy["metadata"]["name"]
    scraper = {"namespaceSelector": {"matchLabels": {"team": "obs"}},
               "podSelector": {"matchLabels": {"app.kubernetes.io/name": "prometheus"}}}
    peers = [{"namespaceSelector": {}, "podSelector": {"matchLabels": {"k8s-app": "kube-dns"}}}]
    extra = [{"to": [{"ipBlock": {"cidr": "10.0.0.9/32"}}], "ports": [{"protocol": "TCP", "port": 4317}]}]
    values = {"networkPolicy": {"metricsFrom": [scraper], "dnsPeers": peers, "extraEgress": extra,
                                "kubernetesApi": {"cidrs": ["10.0.0.1/32"], "ports": [6443]}}}
    policies, _ = _policies(values)
    validate(list(policies.values()))
    assert _ingress_ports(policies["ar-arcoord-gateway"], scraper) == {"metrics"}
    egress = policies["ar-arcoord-egress"]["spec"]["egress"]
    assert egress[0]["to"] == peers and egress[-1] == extra[0]
    api = policies["ar-arcoord-orchestrator"]["spec"]["egress"][-1]
    assert api == {"to": [{"ipBlock": {"cidr": "10.0.0.1/32"}}], "ports": [{"protocol": "TCP", "port": 6443}]}


# --- PodDisruptionBudgets -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "capabilities, api_version",
    [
        ({}, "policy/v1"),  # offline: the newest Kubernetes Helm knows
        ({"kube_version": "1.21.0"}, "policy/v1"),
        ({"kube_version": "1.20.0"}, "policy/v1beta1"),
        ({"api_versions": ["policy/v1beta1/PodDisruptionBudget"]}, "policy/v1beta1"),  # a cluster serving only that
        ({"kube_version": "1.20.0", "api_versions": ["policy/v1/PodDisruptionBudget"]}, "policy/v1"),
    ],
)
def test_pdb_api_version_follows_the_cluster(capabilities, api_version):
    docs = manifests(**capabilities)
    budgets = of_kind(docs, "PodDisruptionBudget")
    assert set(budgets) == {"ar-arcoord-gateway", "ar-arcoord-zenoh", "ar-arcoord-orchestrator"}
    pods = pod_templates(docs)
    for name, budget in budgets.items():
        assert budget["apiVersion"] == api_version
        assert budget["spec"]["maxUnavailable"] == 1 and "minAvailable" not in budget["spec"]
        assert list(selected(budget["spec"]["selector"], pods)) == [name]
    if api_version == "policy/v1":
        validate(list(budgets.values()))


def test_pdb_values():
    budgets = of_kind(manifests({"podDisruptionBudget": {"gateway": {"minAvailable": "50%"},
                                                         "orchestrator": {"minAvailable": 1}}}),
                      "PodDisruptionBudget")
    validate(list(budgets.values()))
    assert budgets["ar-arcoord-gateway"]["spec"]["minAvailable"] == "50%"
    assert budgets["ar-arcoord-orchestrator"]["spec"]["minAvailable"] == 1
    assert "maxUnavailable" not in budgets["ar-arcoord-orchestrator"]["spec"], "Kubernetes takes one of the two"
    assert budgets["ar-arcoord-zenoh"]["spec"]["maxUnavailable"] == 1
    assert not of_kind(manifests({"podDisruptionBudget": {"enabled": False}}), "PodDisruptionBudget")


# --- ServiceMonitor -------------------------------------------------------------------------------------------


def test_service_monitor_is_off_by_default():
    docs = manifests()
    assert not of_kind(docs, "ServiceMonitor")
    assert not [name for name in of_kind(docs, "Service") if name.endswith("-metrics")]


def test_service_monitor_scrapes_the_gateway_and_orchestrator_metrics():
    values = {"serviceMonitor": {"enabled": True, "labels": {"release": "kube-prometheus-stack"},
                                 "namespace": "monitoring"}}
    docs = manifests(values)
    (monitor,) = of_kind(docs, "ServiceMonitor").values()
    assert monitor["apiVersion"] == "monitoring.coreos.com/v1"
    assert monitor["metadata"]["namespace"] == "monitoring"
    assert monitor["metadata"]["labels"]["release"] == "kube-prometheus-stack"
    assert monitor["spec"]["namespaceSelector"] == {"matchNames": ["arns"]}
    (endpoint,) = monitor["spec"]["endpoints"]
    assert endpoint["port"] == "metrics" and endpoint["path"] == "/metrics" and endpoint["scheme"] == "http"
    services = {
        name: service
        for name, service in of_kind(docs, "Service").items()
        if selects(monitor["spec"]["selector"], service["metadata"]["labels"])
    }
    assert set(services) == {"ar-arcoord-gateway-metrics", "ar-arcoord-orchestrator-metrics"}
    validate(list(services.values()))
    pods = pod_templates(docs)
    defaults = chart_values()
    for component in ("gateway", "orchestrator"):
        service = services[f"ar-arcoord-{component}-metrics"]["spec"]
        (port,) = service["ports"]
        assert port["name"] == endpoint["port"] and port["port"] == defaults[component]["metricsPort"]
        targets = selected({"matchLabels": service["selector"]}, pods)
        assert list(targets) == [f"ar-arcoord-{component}"]
        assert port["targetPort"] in {p["name"] for p in container_ports(targets)}


# --- Ingress --------------------------------------------------------------------------------------------------


def _ingress(values: dict, **capabilities) -> tuple[dict, list[dict]]:
    docs = manifests(merge({"ingress": {"enabled": True, "host": "api.ar.example.com", "className": "nginx"}},
                           values), **capabilities)
    (ingress,) = of_kind(docs, "Ingress").values()
    return ingress, docs


def test_ingress_is_off_by_default():
    assert not of_kind(manifests(), "Ingress")


@pytest.mark.parametrize(
    "capabilities",
    [{}, {"kube_version": "1.19.0"}, {"api_versions": ["networking.k8s.io/v1/Ingress"], "kube_version": "1.18.0"}],
)
def test_ingress_v1_reaches_the_orchestrator_api(capabilities):
    ingress, docs = _ingress({"ingress": {"annotations": {"example.com/a": "b"}}}, **capabilities)
    validate([ingress])
    assert ingress["apiVersion"] == "networking.k8s.io/v1"
    assert ingress["metadata"]["annotations"] == {"example.com/a": "b"}
    spec = ingress["spec"]
    assert spec["ingressClassName"] == "nginx" and "tls" not in spec
    (rule,) = spec["rules"]
    (path,) = rule["http"]["paths"]
    assert rule["host"] == "api.ar.example.com" and (path["path"], path["pathType"]) == ("/", "Prefix")
    backend = path["backend"]["service"]
    service = of_kind(docs, "Service")[backend["name"]]
    assert backend["name"] == "ar-arcoord-orchestrator"
    assert backend["port"]["name"] in {p["name"] for p in service["spec"]["ports"]} and backend["port"]["name"] == "api"


@pytest.mark.parametrize(
    "capabilities", [{"kube_version": "1.18.0"}, {"api_versions": ["networking.k8s.io/v1beta1/Ingress"]}]
)
def test_ingress_v1beta1_for_older_clusters(capabilities):
    ingress, _ = _ingress({}, **capabilities)
    assert ingress["apiVersion"] == "networking.k8s.io/v1beta1"
    (path,) = ingress["spec"]["rules"][0]["http"]["paths"]
    assert path["backend"] == {"serviceName": "ar-arcoord-orchestrator", "servicePort": "api"}


def test_ingress_tls():
    """tls.secretName (the chart's certificate) serves the Ingress's host too; ingress.tls, when given, wins."""
    ingress, _ = _ingress({"tls": {"secretName": "arcoord-tls"}})
    validate([ingress])
    assert ingress["spec"]["tls"] == [{"secretName": "arcoord-tls", "hosts": ["api.ar.example.com"]}]
    own = [{"secretName": "edge-cert", "hosts": ["api.ar.example.com", "ar.example.com"]}]
    ingress, _ = _ingress({"tls": {"secretName": "arcoord-tls"}, "ingress": {"tls": own}})
    assert ingress["spec"]["tls"] == own
    ingress, _ = _ingress({"ingress": {"host": ""}, "tls": {"secretName": "arcoord-tls"}})
    validate([ingress])
    assert ingress["spec"]["tls"] == [{"secretName": "arcoord-tls"}] and "host" not in ingress["spec"]["rules"][0]


# --- make images, the base image -------------------------------------------------------------------------------


def _docker_builds(deploy, *variables: str) -> list[tuple[str, str]]:
    result = deploy.run(["make", "-n", "images", *variables])
    assert result.returncode == 0, result.stderr
    builds = []
    for line in result.stdout.splitlines():
        if line.startswith("docker build "):
            words = shlex.split(line)
            assert words[-1] == ".", f"the build context is the repository root: {line}"
            builds.append((words[words.index("-f") + 1], words[words.index("-t") + 1]))
    return builds


def test_make_images_builds_every_image(deploy):
    """One docker build per Dockerfile under services/, after the shared base, each tagged as compose and the chart
    name the image: arcoord/<name>:<appVersion> by default, REGISTRY prefixed and TAG replacing it."""
    with helm.Chart.load(CHART) as chart:
        app_version = chart.metadata["appVersion"]
    builds = _docker_builds(deploy)
    assert builds[0] == ("deploy/base.Dockerfile", f"arcoord/base:{app_version}")
    dockerfiles = sorted(p.relative_to(REPO).as_posix() for p in (REPO / "services").rglob("Dockerfile"))
    assert sorted(f for f, _ in builds[1:]) == dockerfiles
    expected = {path.as_posix(): f"arcoord/{name}:{app_version}" for name, path in deploy.IMAGES.items()}
    assert dict(builds[1:]) == expected
    ours = [v["image"]["repository"] for v in (chart_values()[s] for s in ("gateway", "orchestrator", "globalmap"))]
    pipeline = chart_values()["pipeline"]
    ours += [pipeline[s]["image"]["repository"] for s in ("decoder", "selector")]
    ours += [e["image"]["repository"] for e in pipeline["engines"]]
    assert set(ours) <= {tag.partition(":")[0] for _, tag in builds}, "every image the chart names is built"
    custom = _docker_builds(deploy, "REGISTRY=registry.example.com/ar/", "TAG=dev")
    assert [t for _, t in custom] == [f"registry.example.com/ar/{t.partition(':')[0]}:dev" for _, t in builds]


def test_make_images_without_docker_says_what_to_do(deploy):
    result = deploy.run(["make", "images", "DOCKER=/nonexistent/docker"])
    assert result.returncode != 0
    assert "'/nonexistent/docker' not found: install Docker" in result.stderr


def test_the_base_image(deploy, hadolint):
    """deploy/base.Dockerfile: hadolint-clean, the images' base image, base.txt's requirements, user 10001."""
    path = Path("deploy/base.Dockerfile")
    result = deploy.run([hadolint, "--config", ".hadolint.yaml", "--no-color", path])
    assert result.returncode == 0, result.stdout + result.stderr
    dockerfile = deploy.parse_dockerfile(path)
    (stage,) = dockerfile.stages
    for copy in dockerfile.instructions(stage, "COPY"):
        for source in copy["value"].split()[:-1]:
            assert (REPO / source).is_file(), source
            assert source.startswith(("deploy/requirements/", "deploy/healthcheck.py")), "in .dockerignore's allowlist"
    assert stage.base == "python:3.11-slim-bookworm"
    assert dockerfile.requirement_groups(stage) == ["base"]
    assert dockerfile.instructions(stage, "USER")[-1]["value"] == "10001:10001"
    assert dockerfile.labels(stage)["org.opencontainers.image.title"] == "arcoord-base"


# --- the chart's README ---------------------------------------------------------------------------------------


def test_readme_covers_every_values_section():
    readme = (CHART / "README.md").read_text()
    missing = [section for section in chart_values() if f"`{section}`" not in readme]
    assert not missing, f"helm/arcoord/README.md does not describe {missing}"
    for profile in PROFILES:
        assert f"values-{profile}.yaml" in readme
