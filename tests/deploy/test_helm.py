"""The Helm chart: lints and renders with Helm's own SDK (helm-python-sdk, offline), and what it renders is valid
Kubernetes (kubernetes-validate's offline schemas, strict) and consistent with the images and services."""

from __future__ import annotations

import base64
import importlib
import json
import os
import re
import secrets
import time
from pathlib import Path

import helm_python as helm
import kubernetes_validate
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
CHART = REPO / "helm" / "arcoord"
VALUES = {"gateway": {"publicHost": "ar.example.com"}}
KUBE_VERSIONS = ("1.27.0", kubernetes_validate.utils.latest_version() + ".0")  # the chart's kubeVersion, newest
SETTINGS = {
    "gateway": "arcoord.gateway.settings:GatewaySettings",
    "orchestrator": "arcoord.orchestrator.settings:OrchestratorSettings",
    "decoder": "arcoord.decoder.settings:DecoderSettings",
    "engine": "arcoord.engines.settings:EngineSettings",
    "selector": "arcoord.selector.settings:SelectorSettings",
    "globalmap": "arcoord.globalmap.settings:GlobalMapSettings",
}


def chart_values() -> dict:
    with helm.Chart.load(CHART) as chart:
        return chart.values


def merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def manifests(chart_render, values: dict | None = None) -> list[dict]:
    rendered = chart_render(merge(VALUES, values or {}))
    docs = []
    for path, text in sorted(rendered.items()):
        if path.endswith(".yaml"):
            docs += [d for d in yaml.safe_load_all(text) if d]
    return docs


def by_kind(docs: list[dict], kind: str) -> dict[str, dict]:
    return {d["metadata"]["name"]: d for d in docs if d["kind"] == kind}


def pipeline_pod(docs: list[dict], template: str = "device-pod.yaml") -> dict:
    """A template of the pipeline ConfigMap (the device's pod, a space's global map pod or claim)."""
    config = by_kind(docs, "ConfigMap")["ar-arcoord-pipeline"]
    pod = yaml.safe_load(config["data"][template])
    pod["metadata"]["name"] = "ar-arcoord-dev-demo-phone1"  # what the orchestrator adds
    return pod


def globalmap_pod(docs: list[dict]) -> dict:
    return pipeline_pod(docs, "globalmap-pod.yaml")


def pods(docs: list[dict]) -> dict[str, dict]:
    """Pod specs: each Deployment's template and the pipeline pod (component name -> spec)."""
    specs = {
        name.removeprefix("ar-arcoord-"): d["spec"]["template"]["spec"]
        for name, d in {**by_kind(docs, "Deployment"), **by_kind(docs, "StatefulSet")}.items()
    }
    specs["pipeline"] = pipeline_pod(docs)["spec"]
    specs["globalmap"] = globalmap_pod(docs)["spec"]
    return specs


def test_chart_lints_clean():
    report = helm.lint(CHART, VALUES, strict=True, kube_version="v1.27.0")
    assert not report["errors"], report
    assert [m for m in report["messages"] if m["severity"] >= 2] == [], report


def test_public_host_is_required(chart_render):
    with pytest.raises(helm.HelmError, match="gateway.publicHost is required"):
        chart_render({})


def test_rendered_manifests_validate(chart_render):
    docs = manifests(chart_render)
    kinds = sorted(d["kind"] for d in docs)
    assert kinds == sorted(
        [
            "ConfigMap",
            "ConfigMap",
            "Deployment",
            "Deployment",
            "Deployment",
            "ClusterRole",
            "ClusterRoleBinding",
            "Role",
            "RoleBinding",
            "Secret",  # the tokens and store key
            "Secret",  # the bus's CA and the chart's own roles' certificates
            "Service",
            "Service",
            "Service",
            "ServiceAccount",
            *["NetworkPolicy"] * 7,
            *["PodDisruptionBudget"] * 3,
        ]
    )  # the global maps are the orchestrator's, one per space (globalmap-pod.yaml of the pipeline ConfigMap)
    templates = [pipeline_pod(docs), globalmap_pod(docs), pipeline_pod(docs, "globalmap-pvc.yaml")]
    for version in KUBE_VERSIONS:
        for doc in [*docs, *templates]:
            kubernetes_validate.validate(doc, version, strict=True)


def test_variants_validate(chart_render):
    """Tiers with selectors and tolerations, an existing Secret, a registry, two gateways behind a NodePort."""
    values = {
        "global": {
            "imageRegistry": "registry.example.com/ar/",
            "imageTag": "9.9.9",
            "imagePullSecrets": [{"name": "pull"}],
        },
        "tiers": {
            "edge": {
                "nodeSelector": {"arcoord.io/tier": "edge"},
                "tolerations": [{"key": "edge", "operator": "Exists", "effect": "NoSchedule"}],
            },
            "cloud": {"nodeSelector": {"arcoord.io/tier": "cloud"}, "tolerations": []},
        },
        "secrets": {"existingSecret": "my-arcoord"},
        "bus": {"tls": {"existingSecret": "my-arcoord-bus"}},
        "gateway": {"replicas": 2, "service": {"type": "NodePort"}},
    }
    docs = manifests(chart_render, values)
    for doc in [*docs, pipeline_pod(docs)]:
        kubernetes_validate.validate(doc, KUBE_VERSIONS[-1], strict=True)
    assert "Secret" not in {d["kind"] for d in docs}
    specs = pods(docs)
    for component in ("gateway", "zenoh", "pipeline"):
        assert specs[component]["nodeSelector"] == {"arcoord.io/tier": "edge"}, component
        assert specs[component]["tolerations"][0]["key"] == "edge"
    assert specs["orchestrator"]["nodeSelector"] == {"arcoord.io/tier": "cloud"}
    assert specs["gateway"]["containers"][0]["image"] == "registry.example.com/ar/arcoord/gateway:9.9.9"
    assert specs["zenoh"]["containers"][0]["image"].startswith("eclipse/zenoh:")  # not ours: no registry prefix
    secret_refs = {
        e["valueFrom"]["secretKeyRef"]["name"]
        for s in specs.values()
        for c in s["containers"]
        for e in c.get("env", [])
        if "valueFrom" in e and "secretKeyRef" in e["valueFrom"]
    }
    assert secret_refs == {"my-arcoord"}
    gateway_service = by_kind(docs, "Service")["ar-arcoord-gateway"]["spec"]
    assert gateway_service["sessionAffinity"] == "ClientIP"
    tiers = yaml.safe_load(by_kind(docs, "ConfigMap")["ar-arcoord-pipeline"]["data"]["tiers.yaml"])
    assert tiers == values["tiers"]


def test_short_token_secret_is_refused(chart_render):
    with pytest.raises(helm.HelmError, match="at least 32 bytes"):
        chart_render(merge(VALUES, {"secrets": {"tokenSecret": "short"}}))


@pytest.mark.parametrize(
    "given, refusal",
    [
        ({"adminToken": "admin"}, "adminToken must be at least 32"),
        ({"tokenSecret": "replace-me-with-openssl-rand-hex-32"}, "tokenSecret is a published placeholder"),
        ({"adminToken": "replace-me-with-openssl-rand-hex-32"}, "adminToken is a published placeholder"),
    ],
)
def test_weak_or_placeholder_secrets_are_refused(chart_render, given, refusal):
    with pytest.raises(helm.HelmError, match=refusal):
        chart_render(merge(VALUES, {"secrets": given}))


def test_names_ports_and_selectors(chart_render):
    docs = manifests(chart_render)
    for component, spec in pods(docs).items():
        names = []
        for container in spec["containers"]:
            assert re.fullmatch(r"[a-z0-9]([-a-z0-9]{0,61}[a-z0-9])?", container["name"]), container["name"]
            names += [p["name"] for p in container.get("ports", [])]
        assert len(names) == len(set(names)), f"{component}: port names repeat: {names}"
        assert all(re.fullmatch(r"[a-z0-9]([-a-z0-9]*[a-z0-9])?", n) and len(n) <= 15 for n in names), names
        numbers = [p["containerPort"] for c in spec["containers"] for p in c.get("ports", [])]
        assert len(numbers) == len(set(numbers)), f"{component}: containers of one pod share ports: {numbers}"
    deployments = {**by_kind(docs, "Deployment"), **by_kind(docs, "StatefulSet")}
    for name, service in by_kind(docs, "Service").items():
        labels = deployments[name]["spec"]["template"]["metadata"]["labels"]
        assert service["spec"]["selector"].items() <= labels.items(), name
        container_ports = {
            p["name"] for c in deployments[name]["spec"]["template"]["spec"]["containers"] for p in c["ports"]
        }
        assert {p["targetPort"] for p in service["spec"]["ports"]} <= container_ports
    gateway = by_kind(docs, "Service")["ar-arcoord-gateway"]["spec"]
    assert {(p["port"], p["protocol"]) for p in gateway["ports"]} == {(7600, "UDP"), (7601, "TCP")}
    assert gateway["type"] == "LoadBalancer" and gateway["externalTrafficPolicy"] == "Local"


def test_orchestrator_may_manage_pods_in_its_namespace(chart_render):
    """What the kubernetes backend does and no more (tests/k8s shows the API server refusing the rest)."""
    docs = manifests(chart_render)
    role = by_kind(docs, "Role")["ar-arcoord-orchestrator"]
    verbs = {resource: set(rule["verbs"]) for rule in role["rules"] for resource in rule["resources"]}
    assert verbs == {"pods": {"create", "delete", "get", "list"},
                     "configmaps": {"create", "delete", "get", "list", "patch"},
                     "persistentvolumeclaims": {"create", "delete"},
                     "secrets": {"create"}}  # fmt: skip (each pod's bus certificates: created, never read)
    binding = by_kind(docs, "RoleBinding")["ar-arcoord-orchestrator"]
    assert binding["roleRef"]["name"] == role["metadata"]["name"]
    assert binding["subjects"] == [{"kind": "ServiceAccount", "name": "ar-arcoord-orchestrator", "namespace": "arns"}]
    # Cluster-wide: nodes and the pods bound to them, listed only (placement reads what the nodes hold and what
    # other workloads take of it), named per release namespace; without the pods when told not to count them.
    [nodes] = by_kind(docs, "ClusterRole").values()
    assert nodes["metadata"]["name"] == "arns-ar-arcoord-orchestrator-nodes"
    assert nodes["rules"] == [{"apiGroups": [""], "resources": ["nodes"], "verbs": ["list"]},
                              {"apiGroups": [""], "resources": ["pods"], "verbs": ["list"]}]  # fmt: skip
    [nodes_only] = by_kind(manifests(chart_render, {"orchestrator": {"countOtherWorkloads": False}}),
                           "ClusterRole").values()  # fmt: skip
    assert nodes_only["rules"] == [{"apiGroups": [""], "resources": ["nodes"], "verbs": ["list"]}]
    [nodes_binding] = by_kind(docs, "ClusterRoleBinding").values()
    assert nodes_binding["roleRef"]["name"] == nodes["metadata"]["name"]
    assert nodes_binding["subjects"] == binding["subjects"]
    spec = pods(docs)["orchestrator"]
    assert spec["serviceAccountName"] == "ar-arcoord-orchestrator"
    mounted = {m["mountPath"]: m["name"] for m in spec["containers"][0]["volumeMounts"]}
    env = {e["name"]: e.get("value") for e in spec["containers"][0]["env"]}
    templates = by_kind(docs, "ConfigMap")["ar-arcoord-pipeline"]["data"]
    for name in ("POD_TEMPLATE", "GLOBALMAP_TEMPLATE", "GLOBALMAP_CLAIM_TEMPLATE", "TIERS"):
        path = Path(env[f"ARCOORD_KUBERNETES__{name}"])
        assert path.parent.as_posix() in mounted and path.name in templates, name
    assert env["ARCOORD_KUBERNETES__NAME_PREFIX"] == "ar-arcoord" and env["ARCOORD_KUBERNETES__KIND"] == "edge"
    volume = {v["name"]: v for v in spec["volumes"]}[mounted["/etc/arcoord/pipeline"]]
    assert volume["configMap"]["name"] == "ar-arcoord-pipeline"
    assert env["ARCOORD_GATEWAY_WS_URL"] == "ws://ar.example.com:7601/v1/ws"


def test_prometheus_annotations(chart_render):
    docs = manifests(chart_render)
    workloads = {name: d["spec"]["template"] for name, d in by_kind(docs, "Deployment").items()}
    workloads["globalmap"] = globalmap_pod(docs)
    for name in ("ar-arcoord-gateway", "ar-arcoord-orchestrator", "globalmap"):
        template = workloads[name]
        annotations = template["metadata"]["annotations"]
        assert annotations["prometheus.io/scrape"] == "true"
        ports = {p["containerPort"] for c in template["spec"]["containers"] for p in c.get("ports", ())}
        assert int(annotations["prometheus.io/port"]) in ports
    pod = pipeline_pod(docs)
    assert pod["metadata"]["annotations"]["prometheus.io/scrape"] == "true"
    for container in [c for c in pod["spec"]["containers"] if c["name"] != "router"]:  # the bus's, not a service
        env = {e["name"]: e.get("value") for e in container["env"]}
        metrics = [p for p in container["ports"] if p["name"].startswith("metrics-")]
        assert [p["containerPort"] for p in metrics] == [int(env["ARCOORD_METRICS_PORT"])], container["name"]


def test_the_global_map_pod_of_a_space(chart_render):
    """The orchestrator starts a space's global map from globalmap-pod.yaml (filling in the space and its quotas of
    anchors): its store on the space's claim (globalmap-pvc.yaml), encrypted with the Secret's store key, and its
    vocabulary the image's. Without persistent storage there is no claim template, and the store is an emptyDir."""
    docs = manifests(chart_render)
    pod = globalmap_pod(docs)
    [container] = [c for c in pod["spec"]["containers"] if c["name"] != "router"]
    env = {e["name"]: e for e in container["env"]}
    assert {env[n]["value"] for n in ("ARCOORD_SPACE", "ARCOORD_MAX_ANCHORS", "ARCOORD_ANCHOR_TTL_S")} == {""}
    assert "ARCOORD_DEVICE" not in env
    assert env["ARCOORD_STORE_KEY"]["valueFrom"]["secretKeyRef"]["key"] == "store-key"
    assert env["ARCOORD_VOCABULARY"]["value"] == "/opt/arcoord/orb_vocabulary.txt"
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    assert str(Path(env["ARCOORD_STORE_PATH"]["value"]).parent) == mounts["store"]
    claim = pipeline_pod(docs, "globalmap-pvc.yaml")
    assert claim["kind"] == "PersistentVolumeClaim" and claim["spec"]["resources"]["requests"]["storage"] == "2Gi"
    secret = by_kind(docs, "Secret")["ar-arcoord-secrets"]["data"]
    assert len(base64.b64decode(secret["store-key"])) >= 32

    docs = manifests(chart_render, {"globalmap": {"storage": {"persistent": False}}})
    assert "globalmap-pvc.yaml" not in by_kind(docs, "ConfigMap")["ar-arcoord-pipeline"]["data"]
    env = {e["name"] for e in pods(docs)["orchestrator"]["containers"][0]["env"]}
    assert "ARCOORD_KUBERNETES__GLOBALMAP_CLAIM_TEMPLATE" not in env


def _image_env(deploy, image: str) -> dict[str, str]:
    dockerfile = deploy.parse_dockerfile(deploy.IMAGES[image])
    return dockerfile.env(dockerfile.final)


def test_ports_match_the_images_defaults(chart_render, deploy):
    """The chart's ports are the images' defaults (so compose, the chart and the images agree)."""
    values = chart_values()
    assert _image_env(deploy, "gateway")["ARCOORD_UDP_PORT"] == str(values["gateway"]["udpPort"])
    assert _image_env(deploy, "gateway")["ARCOORD_HTTP_PORT"] == str(values["gateway"]["httpPort"])
    assert _image_env(deploy, "gateway")["ARCOORD_METRICS_PORT"] == str(values["gateway"]["metricsPort"])
    assert _image_env(deploy, "orchestrator")["ARCOORD_API_PORT"] == str(values["orchestrator"]["apiPort"])
    for image, key in (("decoder", "decoder"), ("selector", "selector")):
        env = _image_env(deploy, image)
        assert env["ARCOORD_GRPC_PORT"] == str(values["pipeline"][key]["grpcPort"])
        assert env["ARCOORD_METRICS_PORT"] == str(values["pipeline"][key]["metricsPort"])
    globalmap_env = _image_env(deploy, "globalmap")
    assert globalmap_env["ARCOORD_GRPC_PORT"] == str(values["globalmap"]["grpcPort"])
    assert globalmap_env["ARCOORD_METRICS_PORT"] == str(values["globalmap"]["metricsPort"])
    engine_env = _image_env(deploy, "engine-orbslam3")
    first = values["pipeline"]["engines"][0]
    assert (engine_env["ARCOORD_ENGINE"], engine_env["ARCOORD_GRPC_PORT"]) == (first["name"], str(first["grpcPort"]))
    assert values["zenoh"]["image"]["tag"] == deploy.pins(REPO / "requirements.txt")["eclipse-zenoh"]


def test_engine_ports_follow_the_port_plan():
    """Engine i of the pod listens on 7810+i (gRPC) and 9110+i (metrics): the images' defaults are engine 0's, and
    the engines of one pod (one network namespace) need ports of their own."""
    for i, engine in enumerate(chart_values()["pipeline"]["engines"]):
        assert (engine["grpcPort"], engine["metricsPort"]) == (7810 + i, 9110 + i), engine["name"]


def _engine_images(deploy) -> dict[str, str]:
    """The chart's engine presets -> the image (compose/IMAGES name) their repository names."""
    images = {}
    for engine in chart_values()["pipeline"]["engines"]:
        image = engine["image"]["repository"].rpartition("/")[2]
        assert image in deploy.IMAGES, f"{engine['name']}: {engine['image']['repository']} is no arcoord image"
        images[engine["name"]] = image
    return images


def test_engine_images_run_their_presets(deploy):
    """Each engine runs in the image of its engine: the image's default ARCOORD_ENGINE is one of the chart's presets
    of that image, and every engine image arcoord builds (engine-orbslam3, engine-vio, engine-direct) is in the
    chart."""
    images = _engine_images(deploy)
    assert set(images.values()) == {name for name in deploy.IMAGES if name.startswith("engine-")}
    for image in set(images.values()):
        default = _image_env(deploy, image)["ARCOORD_ENGINE"]
        assert images.get(default) == image, f"{image} runs {default} by default, which the chart runs elsewhere"
    assert images["vio"] == "engine-vio" and images["direct"] == "engine-direct"
    assert {n for n, i in images.items() if i == "engine-orbslam3"} == {"orbslam3-mono", "orbslam3-mono-inertial"}


def test_engine_licences_are_the_images(deploy, chart_render):
    """pipeline.engines[].licence is the image's org.opencontainers.image.licenses label; the install notes name
    the non-Apache images (only the ORB-SLAM3 one) and the Apache ones (vio, direct)."""
    for engine in chart_values()["pipeline"]["engines"]:
        image = engine["image"]["repository"].rpartition("/")[2]
        dockerfile = deploy.parse_dockerfile(deploy.IMAGES[image])
        assert engine["licence"] == dockerfile.labels(dockerfile.final)["org.opencontainers.image.licenses"], image
    notes = " ".join(chart_render(VALUES)["arcoord/templates/NOTES.txt"].split())
    assert (
        "Apache-2.0 (engine images: arcoord/engine-vio, arcoord/engine-direct), except arcoord/engine-orbslam3 "
        "(GPL-3.0-only)."
    ) in notes


def test_pipeline_pod_runs_the_vio_engine(chart_render):
    docs = manifests(chart_render)
    containers = {c["name"]: c for c in pipeline_pod(docs)["spec"]["containers"]}
    assert list(containers) == [
        "router",  # the device's own router on the authenticated bus (bus.tls)
        "decoder",
        "engine-orbslam3-mono-inertial",
        "engine-orbslam3-mono",
        "engine-vio",
        "engine-direct",
        "selector",
    ]
    vio = containers["engine-vio"]
    env = {e["name"]: e.get("value") for e in vio["env"]}
    assert vio["image"] == "arcoord/engine-vio:0.1.0"
    assert env["ARCOORD_ENGINE"] == "vio" and "ARCOORD_VOCABULARY" not in env
    assert (env["ARCOORD_GRPC_PORT"], env["ARCOORD_METRICS_PORT"]) == ("7812", "9112")
    assert {p["containerPort"] for p in vio["ports"]} == {7812, 9112}
    # the image's health check, which presents the engine's bus certificate (Kubernetes' gRPC probe cannot)
    assert vio["startupProbe"]["exec"] == vio["readinessProbe"]["exec"]
    plain = {c["name"]: c for c in pipeline_pod(manifests(chart_render, {"bus": {"tls": {"enabled": False}}}))[
        "spec"]["containers"]}["engine-vio"]  # fmt: skip
    assert plain["startupProbe"]["grpc"]["port"] == plain["readinessProbe"]["grpc"]["port"] == 7812  # 1.24+
    assert vio["resources"] == {"requests": {"cpu": "500m", "memory": "512Mi"}, "limits": {"cpu": "1", "memory": "1Gi"}}
    selector = {e["name"]: e.get("value") for e in containers["selector"]["env"]}
    assert selector["ARCOORD_ENGINES"] == ""  # the orchestrator fills in the device's engines


def test_the_direct_engine_is_available_but_no_default(chart_render, deploy):
    """The experimental direct engine: a container of the pipeline template (engine 3: 7813 / 9113) from its own
    image, with that image's licence (Apache-2.0) in values and in the install notes; but a device runs it only when
    its registration names it: the orchestrator's default engines and the named combinations leave it out."""
    from arcoord.orchestrator.backends.base import ENGINE_PRESETS, engines_of
    from arcoord.orchestrator.settings import OrchestratorSettings

    entry = {e["name"]: e for e in chart_values()["pipeline"]["engines"]}["direct"]
    dockerfile = deploy.parse_dockerfile(deploy.IMAGES["engine-direct"])
    assert entry["licence"] == dockerfile.labels(dockerfile.final)["org.opencontainers.image.licenses"] == "Apache-2.0"
    rendered = chart_render(VALUES)
    notes = " ".join(rendered["arcoord/templates/NOTES.txt"].split())
    apache = re.search(r"Apache-2.0 \(engine images: ([^)]*)\)", notes)
    assert apache and "arcoord/engine-direct" in apache.group(1).split(", "), notes
    docs = manifests(chart_render)
    direct = {c["name"]: c for c in pipeline_pod(docs)["spec"]["containers"]}["engine-direct"]
    env = {e["name"]: e.get("value") for e in direct["env"]}
    assert direct["image"] == "arcoord/engine-direct:0.1.0"
    assert env["ARCOORD_ENGINE"] == "direct" and "ARCOORD_VOCABULARY" not in env
    assert (env["ARCOORD_GRPC_PORT"], env["ARCOORD_METRICS_PORT"]) == ("7813", "9113")
    assert {p["containerPort"] for p in direct["ports"]} == {7813, 9113}
    assert direct["startupProbe"]["exec"] == direct["readinessProbe"]["exec"]
    orchestrator = {e["name"]: e.get("value") for e in pods(docs)["orchestrator"]["containers"][0]["env"]}
    default = orchestrator.get("ARCOORD_DEFAULT_ENGINES", OrchestratorSettings.model_fields["default_engines"].default)
    assert "direct" not in engines_of(default), default
    assert [name for name, engines in ENGINE_PRESETS.items() if "direct" in engines] == ["direct"]


def test_pipeline_pod_has_what_device_plan_gives(chart_render, deploy, tmp_path):
    """Every variable the orchestrator's device_plan sets for a service (decoder, each engine, selector: the
    calibration in all of them) is an entry of that container, for the orchestrator to fill in; the vocabulary
    is the ORB-SLAM3 image's own (its ENV)."""
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.engines import registry
    from arcoord.orchestrator.backends.base import ENGINE_PRESETS, DeviceSpec, VideoSpec, device_plan
    from arcoord.orchestrator.settings import OrchestratorSettings

    calibration_json = None
    for line in (REPO / ".env.example").read_text().splitlines():
        if line.startswith("ARCOORD_CALIBRATION="):
            calibration_json = line.split("=", 1)[1].strip("'")
    calibration = DeviceCalibration.from_json(calibration_json)
    vocabulary = tmp_path / "vocabulary.txt"
    vocabulary.write_text("")
    settings = OrchestratorSettings(token_secret=secrets.token_hex(32), vocabulary=vocabulary)
    containers = {c["name"]: c for c in pipeline_pod(manifests(chart_render))["spec"]["containers"]}
    images = _engine_images(deploy)
    for preset in ENGINE_PRESETS:
        video = VideoSpec(int(calibration.camera.width), int(calibration.camera.height), calibration.camera.rate_hz)
        for plan in device_plan(DeviceSpec("demo", "phone1", calibration, video, preset), settings):
            container = containers[plan.name.replace(":", "-")]
            names = {e["name"] for e in container["env"]}
            wanted = set(plan.env) - {"ARCOORD_VOCABULARY"}
            assert wanted <= names, f"{preset}: {container['name']} lacks {sorted(wanted - names)}"
            assert "ARCOORD_CALIBRATION" in names, container["name"]
            engine = plan.name.removeprefix("engine:")
            if plan.name.startswith("engine:") and registry.preset(engine).needs_vocabulary:
                assert _image_env(deploy, images[engine]).get("ARCOORD_VOCABULARY"), images[engine]


def test_engines_are_known_presets(chart_render):
    from arcoord.engines import registry

    values = chart_values()
    for engine in values["pipeline"]["engines"]:
        registry.preset(engine["name"])  # raises for an unknown engine


def _settings_fields(component: str) -> set[str]:
    module, cls_name = SETTINGS[component].split(":")
    return set(getattr(importlib.import_module(module), cls_name).model_fields)


def test_environment_names_are_settings_fields(chart_render):
    """Every ARCOORD_* variable the chart sets is a field of that service's settings (a typo would be ignored)."""
    specs = pods(manifests(chart_render))
    containers = {
        "gateway": specs["gateway"]["containers"][0],
        "orchestrator": specs["orchestrator"]["containers"][0],
        "globalmap": specs["globalmap"]["containers"][0],
    }
    for container in specs["pipeline"]["containers"]:
        containers[container["name"].split("-")[0]] = container
    # the routers' env is the orchestrator's to read (kubeobjects.router_endpoints), for their router.json
    for spec in (specs["pipeline"], specs["globalmap"]):
        router = containers.pop("router", None) or next(c for c in spec["containers"] if c["name"] == "router")
        assert {e["name"] for e in router["env"]} == {"ARCOORD_BUS__LISTEN", "ARCOORD_BUS__CONNECT"}
    containers["globalmap"] = next(c for c in specs["globalmap"]["containers"] if c["name"] == "globalmap")
    problems = []
    for component, container in containers.items():
        fields = _settings_fields(component)
        for name in (e["name"] for e in container["env"] if e["name"].startswith("ARCOORD_")):
            if name[len("ARCOORD_") :].lower().split("__")[0] not in fields:
                problems.append(f"{component}: {name}")
    assert not problems, "not a settings field: " + ", ".join(problems)


def test_zenoh_router_config_equals_the_compose_one(chart_render, repo):
    """On a plain bus (deploy/zenoh/router.json5 is compose's plain router; its authenticated one is written by
    `arcoord bus-pki`, and the chart's is tested below)."""
    import zenoh

    docs = manifests(chart_render, {"bus": {"tls": {"enabled": False}}})
    rendered = zenoh.Config.from_json5(by_kind(docs, "ConfigMap")["ar-arcoord-zenoh"]["data"]["router.json5"])
    reference = zenoh.Config.from_file(str(repo / "deploy/zenoh/router.json5"))
    for key in (
        "mode",
        "listen/endpoints",
        "scouting/multicast/enabled",
        "scouting/gossip/enabled",
        "adminspace",
        "plugins/rest",
    ):
        assert json.loads(rendered.get_json(key)) == json.loads(reference.get_json(key)), key
    service = by_kind(docs, "Service")["ar-arcoord-zenoh"]["spec"]
    assert [p["port"] for p in service["ports"]] == [7447], "only the Zenoh port: the REST plugin stays private"


def test_chart_app_version_is_the_package_version():
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    with helm.Chart.load(CHART) as chart:
        assert chart.metadata["appVersion"] == project["version"]


def test_the_learned_selector_is_a_value_away(chart_render, deploy, repo):
    """``pipeline.selector.model``: the orchestrator hands it to every device's selector; ``shipped`` (the default)
    takes the selector image's models, one per standard engine set; empty forwards."""
    from arcoord.orchestrator.backends.base import ENGINE_PRESETS
    from arcoord.selector.model import find_model
    from arcoord.selector.settings import SHIPPED_MODEL_DIRS

    def orchestrator_env(values=None):
        return {
            e["name"]: e.get("value")
            for e in pods(manifests(chart_render, values))["orchestrator"]["containers"][0]["env"]
        }

    assert orchestrator_env()["ARCOORD_SELECTOR_MODEL"] == "shipped"
    assert orchestrator_env({"pipeline": {"selector": {"model": ""}}})["ARCOORD_SELECTOR_MODEL"] == ""
    models = "/opt/arcoord/selector-models"
    env = orchestrator_env({"pipeline": {"selector": {"model": models}}})
    assert env["ARCOORD_SELECTOR_MODEL"] == models
    assert models in [str(d) for d in SHIPPED_MODEL_DIRS]  # where "shipped" looks first
    dockerfile = (repo / "services/selector/Dockerfile").read_text()
    assert f"COPY deploy/selector-models/ {models}/" in dockerfile
    for engines in (ENGINE_PRESETS["orbslam3+vio"], ("vio", "orbslam3-mono-inertial", "direct")):
        assert set(find_model(repo / "deploy/selector-models", tuple(engines)).engines) == set(engines)


def test_a_tls_secret_serves_tls_at_the_edges(chart_render):
    """tls.secretName: the gateway and the orchestrator mount that Secret and serve TLS with it (their probes and
    Prometheus follow), devices are told wss://; nothing else changes, and without it nothing of TLS is rendered."""
    docs = manifests(chart_render, {"tls": {"secretName": "arcoord-tls"}})
    for version in KUBE_VERSIONS:
        for doc in [*docs, pipeline_pod(docs)]:
            kubernetes_validate.validate(doc, version, strict=True)
    specs = pods(docs)
    for component in ("gateway", "orchestrator"):
        container = specs[component]["containers"][0]
        env = {e["name"]: e.get("value") for e in container["env"]}
        (mount,) = [m for m in container["volumeMounts"] if m["name"] == "tls"]
        assert mount["readOnly"] and env["ARCOORD_TLS_CERT"] == f"{mount['mountPath']}/tls.crt", component
        assert env["ARCOORD_TLS_KEY"] == f"{mount['mountPath']}/tls.key", component
        (volume,) = [v for v in specs[component]["volumes"] if v["name"] == "tls"]
        assert volume["secret"]["secretName"] == "arcoord-tls", component
        for probe in ("readinessProbe", "livenessProbe"):
            assert container[probe]["httpGet"]["scheme"] == "HTTPS", (component, probe)
    orchestrator = {e["name"]: e.get("value") for e in specs["orchestrator"]["containers"][0]["env"]}
    assert orchestrator["ARCOORD_GATEWAY_WS_URL"] == "wss://ar.example.com:7601/v1/ws"
    annotations = by_kind(docs, "Deployment")["ar-arcoord-orchestrator"]["spec"]["template"]["metadata"]["annotations"]
    # Prometheus scrapes the orchestrator's own metrics port, in plain HTTP whether or not its API serves TLS
    assert "prometheus.io/scheme" not in annotations and annotations["prometheus.io/port"] == "9104"
    assert orchestrator["ARCOORD_METRICS_PORT"] == "9104"
    for component, spec in specs.items():
        if component not in ("gateway", "orchestrator"):
            assert not any(v["name"] == "tls" for v in spec.get("volumes", [])), component
    plain = pods(manifests(chart_render))
    for component in ("gateway", "orchestrator"):
        container = plain[component]["containers"][0]
        assert not any(e["name"].startswith("ARCOORD_TLS") for e in container["env"]), component
        assert "scheme" not in container["readinessProbe"]["httpGet"], component




def _resolved_env(container: dict, docs: list[dict], bus: Path | None = None) -> dict[str, str]:
    """A container's env as its kubelet gives it: secrets from the chart's Secret, the namespace from the pod; its
    bus files (/run/arcoord/bus*) in ``bus`` (``bus_mount``)."""
    from arcoord.orchestrator.kubetesting import container_env

    secret = by_kind(docs, "Secret")["ar-arcoord-secrets"]["data"]
    env = container_env(container, lambda name, key: base64.b64decode(secret[key]).decode(), "arns")
    if bus is not None:
        env = {k: re.sub(r"^/run/arcoord/bus(-ca)?", str(bus), v) for k, v in env.items()}
    return env


def bus_mount(docs: list[dict], folder: Path) -> Path:
    """The chart's bus Secret in ``folder`` with a certificate of it as service.pem/.key: what each container
    mounts (the CA's key too, as the orchestrator's bus-ca does)."""
    bus_files(docs, folder)
    for ext in ("pem", "key"):
        (folder / f"service.{ext}").write_bytes((folder / f"gateway.{ext}").read_bytes())
    return folder


def test_every_service_builds_its_settings_from_the_chart_env(chart_render, monkeypatch, tmp_path):
    """Each container's env builds its service's settings: the gateway's and the orchestrator's as rendered, the
    pipeline's and the global map's as the orchestrator fills them in (kubeobjects, from device_plan and space_plan).
    So no setting of the chart names something the code lacks, or a value it refuses. (tests/k8s starts the
    orchestrator itself with this env against a real API server.)"""
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.settings import load_settings
    from arcoord.orchestrator.backends import kubeobjects
    from arcoord.orchestrator.backends.base import DeviceSpec, SpaceSpec, VideoSpec, device_plan, space_plan
    from arcoord.orchestrator.settings import OrchestratorSettings

    docs = manifests(chart_render)
    specs = pods(docs)
    bus = bus_mount(docs, tmp_path / "bus")
    owner = {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": "ar-arcoord-dev-x", "namespace": "arns",
                                                                   "uid": "1"}}  # fmt: skip
    orchestrator = _resolved_env(specs["orchestrator"]["containers"][0], docs, bus)
    for name, value in orchestrator.items():
        monkeypatch.setenv(name, value)
    settings = load_settings(OrchestratorSettings)
    assert settings.backend == "kubernetes" and settings.kubernetes.namespace == "arns"
    camera = {"width": 640, "height": 480, "fu": 458.0, "fv": 457.0, "cu": 320.0, "cv": 240.0}
    calibration = DeviceCalibration.from_dict({"camera": camera, "imu": {"rate_hz": 200.0}})
    containers = [("gateway", specs["gateway"]["containers"][0])]
    for preset in ("orbslam3+vio", "orbslam3-mono", "direct"):
        spec = DeviceSpec("demo", "phone1", calibration, VideoSpec(640, 480, 30.0), preset)
        plans = device_plan(spec, settings, image_vocabulary=True)
        pod = kubeobjects.device_pod(pipeline_pod(docs), owner, spec, plans, None)
        containers += [(c["name"].split("-")[0], c) for c in pod["spec"]["containers"] if c["name"] != "router"]
    space = SpaceSpec("demo", 100, 3600.0)
    pod = kubeobjects.globalmap_pod(globalmap_pod(docs), owner, space, space_plan(space, settings, None), "claim", None)
    containers.append(("globalmap", next(c for c in pod["spec"]["containers"] if c["name"] == "globalmap")))
    for component, container in containers:
        module, cls_name = SETTINGS[component].split(":")
        cls = getattr(importlib.import_module(module), cls_name)
        with monkeypatch.context() as env:
            for name in [n for n in os.environ if n.startswith("ARCOORD_")]:
                env.delenv(name)
            for name, value in _resolved_env(container, docs, bus).items():
                env.setenv(name, value)
            built = load_settings(cls)
        if component != "gateway":
            assert built.space == "demo", container["name"]


def test_linked_routers_carry_a_devices_keyframes_to_another_clusters_global_map(chart_render):
    """zenoh.connect links this cluster's router to another's: a keyframe a device's engine publishes through one
    reaches a global map that is a client of the other. Two real routers on loopback, the second run with the
    chart's own rendered configuration (its listen port and REST plugin moved off the pod's fixed ports)."""
    import threading

    import zenoh

    from arcoord.common import keys
    from arcoord.common.bus import client_settings, open_router, open_session
    from arcoord.common.net import free_port

    cloud = f"tcp/127.0.0.1:{free_port()}"
    docs = manifests(chart_render, {"zenoh": {"connect": [cloud]}, "bus": {"tls": {"enabled": False}}})
    rendered = by_kind(docs, "ConfigMap")["ar-arcoord-zenoh"]["data"]["router.json5"]
    config = zenoh.Config.from_json5(rendered)
    assert json.loads(config.get_json("connect/endpoints")) == [cloud]
    edge = f"tcp/127.0.0.1:{free_port()}"
    config.insert_json5("listen/endpoints", json.dumps([edge]))
    config.insert_json5("plugins", "{}")
    key = keys.keyframe("lab", "phone1", "vio")
    got = threading.Event()
    with open_router(cloud), zenoh.open(config), open_session(client_settings(cloud)) as globalmap, \
            open_session(client_settings(edge)) as engine:  # fmt: skip
        subscriber = globalmap.declare_subscriber(key, lambda sample: got.set())
        for _ in range(50):  # until the routers have exchanged the subscription
            engine.put(key, b"keyframe")
            if got.wait(0.1):
                break
        subscriber.undeclare()
    assert got.is_set(), "the keyframe did not cross the linked routers"
    policy = by_kind(docs, "NetworkPolicy")["ar-arcoord-zenoh"]["spec"]
    assert "Egress" in policy["policyTypes"] and policy["egress"][0]["ports"] == [{"protocol": "TCP",
                                                                                  "port": int(cloud.rsplit(":")[1])}]


def test_placement_across_clusters_reads_the_clusters_secret(chart_render):
    docs = manifests(chart_render, {"orchestrator": {"clustersSecret": "arcoord-clusters"}})
    spec = pods(docs)["orchestrator"]
    env = {e["name"]: e.get("value") for e in spec["containers"][0]["env"]}
    mounts = {m["name"]: m["mountPath"] for m in spec["containers"][0]["volumeMounts"]}
    assert Path(env["ARCOORD_KUBERNETES__CLUSTERS"]).parent.as_posix() == mounts["clusters"]
    assert {v["name"]: v for v in spec["volumes"]}["clusters"]["secret"]["secretName"] == "arcoord-clusters"
    assert "ARCOORD_KUBERNETES__CLUSTERS" not in {e["name"] for e in pods(manifests(chart_render))["orchestrator"][
        "containers"][0]["env"]}  # fmt: skip


def test_the_placement_benchmark_uses_the_charts_requests():
    """``arcoord bench placement`` sizes devices by the chart's requests (it runs without the chart)."""
    from arcoord.cli.placement_bench import CHART_REQUESTS
    from arcoord.orchestrator.backends.kubeobjects import cpu_millicores, memory_mebibytes

    pipeline = chart_values()["pipeline"]
    requests = {name: pipeline[name]["resources"]["requests"] for name in ("decoder", "selector")}
    requests |= {f"engine:{e['name']}": e["resources"]["requests"] for e in pipeline["engines"]}
    assert CHART_REQUESTS == {name: (cpu_millicores(r["cpu"]), memory_mebibytes(r["memory"]))
                              for name, r in requests.items()}  # fmt: skip


# -- the authenticated bus -------------------------------------------------------------------------------------


def bus_files(docs: list[dict], folder: Path) -> Path:
    """The chart's bus Secret written to ``folder`` (a file per key), as its pods mount it."""
    folder.mkdir(parents=True, exist_ok=True)
    for key, value in by_kind(docs, "Secret")["ar-arcoord-bus"]["data"].items():
        (folder / key).write_bytes(base64.b64decode(value))
    return folder


def test_the_shared_router_rules_are_busacls(repo):
    """files/shared-router-acl.json is what arcoord.common.busacl gives (regenerate it from there when this fails)."""
    from arcoord.common import busacl

    shipped = json.loads((repo / "helm/arcoord/files/shared-router-acl.json").read_text())
    assert shipped == json.loads(json.dumps(busacl.shared_router_acl()))


def test_every_component_is_on_the_authenticated_bus_by_default(chart_render):
    docs = manifests(chart_render)
    router = by_kind(docs, "ConfigMap")["ar-arcoord-zenoh"]["data"]["router.json5"]
    import zenoh

    config = zenoh.Config.from_json5(router)
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(config.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(config.get_json("access_control/enabled")) is True
    specs = pods(docs)
    for component in ("gateway", "orchestrator", "zenoh"):
        [container] = specs[component]["containers"]
        mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
        assert mounts["bus"] == "/run/arcoord/bus"
        [volume] = [v for v in specs[component]["volumes"] if v["name"] == "bus"]
        role = "router" if component == "zenoh" else component
        # its own certificate and key, never another role's, and the CA's key only for the orchestrator
        assert [i["key"] for i in volume["secret"]["items"]] == ["ca.pem", f"{role}.pem", f"{role}.key"]
        if component != "zenoh":
            env = {e["name"]: e.get("value") for e in container["env"]}
            assert env["ARCOORD_BUS__CONNECT"] == "tls/ar-arcoord-zenoh:7447"
            assert env["ARCOORD_BUS__TLS_CERT"] == "/run/arcoord/bus/service.pem"
    [orchestrator] = specs["orchestrator"]["containers"]
    env = {e["name"]: e.get("value") for e in orchestrator["env"]}
    assert env["ARCOORD_BUS_PKI_DIR"] == "/run/arcoord/bus-ca" and env["ARCOORD_BUS_TENANT_ROUTERS"] == "true"
    [ca] = [v for v in specs["orchestrator"]["volumes"] if v["name"] == "bus-ca"]
    assert [i["key"] for i in ca["secret"]["items"]] == ["ca.pem", "ca.key"]
    # a tenant's pod: its router first, each container on it with its own files of the pod's Secret
    for spec in (specs["pipeline"], specs["globalmap"]):
        names = [c["name"] for c in spec["containers"]]
        assert names[0] == "router"
        volumes = {v["name"]: v for v in spec["volumes"]}
        for container in spec["containers"]:
            volume = volumes[f"bus-{container['name']}"]["secret"]
            assert volume["secretName"] == ""  # the orchestrator's, per pod
            assert [i["key"] for i in volume["items"]][:3] == ["ca.pem", f"{container['name']}.pem",
                                                               f"{container['name']}.key"]  # fmt: skip
            env = {e["name"]: e.get("value") for e in container.get("env") or []}
            if container["name"] != "router":
                assert env["ARCOORD_BUS__CONNECT"] == "tls/localhost:7447"
                probe = container["readinessProbe"]
                assert "exec" in probe, "a native gRPC probe cannot present a certificate"
        [router] = [c for c in spec["containers"] if c["name"] == "router"]
        env = {e["name"]: e["value"] for e in router["env"]}
        assert env == {"ARCOORD_BUS__LISTEN": "tls/127.0.0.1:7447", "ARCOORD_BUS__CONNECT": "tls/ar-arcoord-zenoh:7447"}


def test_a_plain_bus_is_one_value_away(chart_render):
    docs = manifests(chart_render, {"bus": {"tls": {"enabled": False}}})
    assert "ar-arcoord-bus" not in by_kind(docs, "Secret")
    specs = pods(docs)
    assert [c["name"] for c in specs["pipeline"]["containers"]][0] == "decoder"
    for spec in specs.values():
        assert not [v for v in spec.get("volumes") or [] if v["name"].startswith("bus")]
    router = by_kind(docs, "ConfigMap")["ar-arcoord-zenoh"]["data"]["router.json5"]
    assert "access_control" not in router and "tcp/0.0.0.0:7447" in router


def test_an_existing_bus_secret_replaces_the_generated_one(chart_render):
    docs = manifests(chart_render, {"bus": {"tls": {"existingSecret": "shared-bus-ca"}}})
    assert "ar-arcoord-bus" not in by_kind(docs, "Secret")
    specs = pods(docs)
    for component in ("gateway", "orchestrator", "zenoh"):
        assert {v["secret"]["secretName"] for v in specs[component]["volumes"]
                if v["name"].startswith("bus")} == {"shared-bus-ca"}  # fmt: skip


def test_the_charts_certificates_carry_its_bus_with_its_rules(chart_render, tmp_path):
    """The shared router run with the chart's rendered configuration and generated certificates (paths moved from
    the pod's mount to a folder, its port off the pod's): the gateway's video for one device reaches that device's
    pipeline router, whose certificate the orchestrator issues from the chart's CA; a device's engine certificate
    on the shared router itself is refused, since that router knows roles and no tenant."""
    import threading

    import zenoh

    from arcoord.common import busacl, keys
    from arcoord.common.bus import client_settings, open_session
    from arcoord.common.buspki import BusCA
    from arcoord.common.net import free_port

    docs = manifests(chart_render)
    folder = bus_files(docs, tmp_path / "bus")
    (folder / "service.pem").write_bytes((folder / "router.pem").read_bytes())
    (folder / "service.key").write_bytes((folder / "router.key").read_bytes())
    ca = BusCA.load(folder)  # the orchestrator's mount of the chart's CA (RSA, from Helm's genCA)
    for cn in (busacl.PIPELINE_ROUTER, busacl.engine_cn("lab", "phone1", "vio")):
        ca.issue(folder, cn)
    rendered = by_kind(docs, "ConfigMap")["ar-arcoord-zenoh"]["data"]["router.json5"]
    config = zenoh.Config.from_json5(rendered.replace("/run/arcoord/bus", str(folder)))
    port = free_port()
    config.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    config.insert_json5("plugins", "{}")

    def identity(cn: str) -> dict:
        return {"tls_ca": str(folder / "ca.pem"), "tls_cert": str(folder / f"{cn}.pem"),
                "tls_key": str(folder / f"{cn}.key")}  # fmt: skip

    endpoint = f"tls/localhost:{port}"
    video = keys.video("lab", "phone1")
    got = {"pipeline": threading.Event(), "engine": threading.Event()}
    with zenoh.open(config), open_session(client_settings(endpoint, **identity("gateway"))) as gateway, \
            open_session(client_settings(endpoint, **identity(busacl.PIPELINE_ROUTER))) as pipeline, \
            open_session(client_settings(endpoint, **identity(busacl.engine_cn("lab", "phone1", "vio")))) as engine:
        pipeline.declare_subscriber(video, lambda s: got["pipeline"].set())
        engine.declare_subscriber(video, lambda s: got["engine"].set())
        for _ in range(50):
            gateway.put(video, b"frame")
            if got["pipeline"].wait(0.1):
                break
        time.sleep(0.3)
    assert got["pipeline"].is_set(), "the device's video did not reach its pipeline's router"
    assert not got["engine"].is_set(), "a tenant's certificate read video through the shared router"
