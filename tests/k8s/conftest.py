"""Fixtures of the Kubernetes tests: a real control plane on loopback (etcd, kube-apiserver, kube-scheduler, kube-
controller-manager) with an edge and a cloud node whose kubelet's part a stand-in plays (no container runtime runs
here: see ``arcoord.orchestrator.kubetesting.Kubelet``), and the chart's templates rendered as the orchestrator
reads them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from arcoord.orchestrator.kubetesting import BUILD_SCRIPT, ControlPlane, Kubelet, NodeSpec, missing_binaries

REPO = Path(__file__).resolve().parents[2]
CHART = REPO / "helm" / "arcoord"
RELEASE_VALUES = {"gateway": {"publicHost": "ar.example.com"}}
NAMESPACE = "arcoord"  # of the release
# The chart's tiers as a user labels nodes (values.yaml: tiers.<kind>.nodeSelector).
TIER_LABEL = "arcoord.io/tier"
TIERED = {"tiers": {"edge": {"nodeSelector": {TIER_LABEL: "edge"}}, "cloud": {"nodeSelector": {TIER_LABEL: "cloud"}}}}


def nodes(prefix: str, edge_cpu: str = "4", cloud_cpu: str = "16") -> list[NodeSpec]:
    return [NodeSpec(f"{prefix}-edge-0", {TIER_LABEL: "edge"}, cpu=edge_cpu),
            NodeSpec(f"{prefix}-cloud-0", {TIER_LABEL: "cloud"}, cpu=cloud_cpu)]  # fmt: skip


def start_cluster(folder: Path, node_specs: list[NodeSpec]) -> tuple[ControlPlane, Kubelet, object]:
    """A started control plane, its kubelet stand-in and an admin API client."""
    from kubernetes import config

    missing = missing_binaries()
    if missing:
        pytest.fail(f"the Kubernetes control plane is not built ({', '.join(missing)}): run {BUILD_SCRIPT} "
                    "(`make test` does)", pytrace=False)  # fmt: skip
    plane = ControlPlane(folder)
    plane.start()
    api = config.new_client_from_config(str(plane.kubeconfig()))
    kubelet = Kubelet(api, node_specs).start()
    return plane, kubelet, api


@pytest.fixture(scope="module")
def cluster(tmp_path_factory) -> Iterator[tuple[ControlPlane, Kubelet, object]]:
    plane, kubelet, api = start_cluster(tmp_path_factory.mktemp("kube"), nodes("a"))
    try:
        yield plane, kubelet, api
    finally:
        kubelet.stop()
        api.close()
        plane.close()


@pytest.fixture(scope="module")
def rendered_chart(cluster) -> list[dict]:
    """The chart's manifests as ``helm install`` renders them for the control plane (its capabilities: Kubernetes
    1.20.2 and the API versions it serves), nothing installed."""
    import helm_python as helm

    plane, _, _ = cluster
    with helm.Config(kubeconfig_path=str(plane.kubeconfig()), namespace=NAMESPACE) as config, \
            helm.Chart.load(CHART) as chart:  # fmt: skip
        release = config.install(chart, "ar", {**RELEASE_VALUES, **TIERED}, namespace=NAMESPACE, dry_run="server")
    return [d for d in yaml.safe_load_all(release["manifest"]) if d]


@pytest.fixture(scope="module")
def chart_templates(rendered_chart, tmp_path_factory) -> Path:
    """The pipeline ConfigMap's files (device-pod.yaml, globalmap-pod.yaml, ...) in a folder, as the chart mounts
    them into the orchestrator at /etc/arcoord/pipeline."""
    folder = tmp_path_factory.mktemp("pipeline")
    [config_map] = [d for d in rendered_chart if d["kind"] == "ConfigMap" and
                    d["metadata"]["name"].endswith("-pipeline")]  # fmt: skip
    for name, text in config_map["data"].items():
        (folder / name).write_text(text)
    return folder
