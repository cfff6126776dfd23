"""What a cluster's nodes hold for a tier's pods: Ready, not cordoned, labels matching, taints tolerated, less what
other workloads' pods bound to them request."""

from __future__ import annotations

from arcoord.orchestrator.backends.kubeobjects import (
    MANAGED_BY,
    MANAGER,
    node_loads,
    node_schedulable,
    scheduling_of,
    tolerates,
)

EDGE = {"arcoord.io/tier": "edge"}


def node(name: str, cpu: str = "4", memory: str = "16Gi", labels: dict | None = None, ready: str = "True",
         unschedulable: bool = False, taints: list | None = None) -> dict:  # fmt: skip
    return {"metadata": {"name": name, "labels": {"kubernetes.io/hostname": name, **(labels or EDGE)}},
            "spec": {"unschedulable": unschedulable, "taints": taints or []},
            "status": {"allocatable": {"cpu": cpu, "memory": memory, "pods": "110"},
                       "conditions": [{"type": "MemoryPressure", "status": "False"},
                                      {"type": "Ready", "status": ready}]}}  # fmt: skip


def test_only_ready_schedulable_matching_nodes_count():
    nodes = [
        node("a", cpu="3500m", memory="16318036Ki"),  # a kubelet's figures, net of what it reserves
        node("b", cpu="2", memory="8Gi"),
        node("not-ready", ready="False"),
        node("unknown", ready="Unknown"),
        node("cordoned", unschedulable=True),
        node("cloud", labels={"arcoord.io/tier": "cloud"}),
        node("gpu-only", taints=[{"key": "gpu", "value": "yes", "effect": "NoSchedule"}]),
        node("prefers", cpu="1", memory="1Gi", taints=[{"key": "slow", "effect": "PreferNoSchedule"}]),
    ]
    sizes = [(n.name, n.cpu_m, n.memory_mib) for n in node_loads(nodes, None, EDGE, [], "arcoord")]
    assert sizes == [("a", 3500, 15936), ("b", 2000, 8192), ("prefers", 1000, 1024)]
    assert len(node_loads(nodes, None, {}, [], "arcoord")) == 4  # no selector: the cloud node too
    assert node_loads([], None, EDGE, [], "arcoord") == []
    no_conditions = node("fresh")
    del no_conditions["status"]["conditions"]
    assert not node_schedulable(no_conditions, EDGE, [])  # a node not yet reported Ready takes no pod


def test_tolerations_match_as_the_scheduler_matches_them():
    taint = {"key": "gpu", "value": "yes", "effect": "NoSchedule"}
    assert tolerates([{"key": "gpu", "operator": "Equal", "value": "yes", "effect": "NoSchedule"}], taint)
    assert tolerates([{"key": "gpu", "value": "yes"}], taint)  # Equal by default; any effect
    assert tolerates([{"key": "gpu", "operator": "Exists"}], taint)
    assert tolerates([{"operator": "Exists"}], taint)  # an empty key with Exists tolerates every taint
    assert not tolerates([{"key": "gpu", "value": "no"}], taint)
    assert not tolerates([{"key": "gpu", "operator": "Exists", "effect": "NoExecute"}], taint)
    assert not tolerates([{"key": "other", "operator": "Exists"}], taint)
    assert not tolerates([], taint)
    tainted = node("g", taints=[taint, {"key": "zone", "value": "x", "effect": "NoExecute"}])
    assert not node_schedulable(tainted, EDGE, [{"key": "gpu", "operator": "Exists"}])  # each taint must be
    assert node_schedulable(tainted, EDGE, [{"key": "gpu", "operator": "Exists"}, {"key": "zone", "value": "x"}])


def test_a_tier_places_as_the_pod_is_placed():
    template = {"spec": {"nodeSelector": {"pool": "ar"}, "tolerations": [{"key": "a", "operator": "Exists"}],
                         "containers": []}}  # fmt: skip
    assert scheduling_of(template, None) == ({"pool": "ar"}, [{"key": "a", "operator": "Exists"}])
    tier = {"nodeSelector": EDGE, "tolerations": []}
    assert scheduling_of(template, tier) == (EDGE, [])  # a tier replaces the template's, as device_pod does
    assert scheduling_of({"spec": {}}, {}) == ({}, [])


def pod(name: str, node: str | None, cpu: list[str], memory: list[str], namespace: str = "default",
        phase: str = "Running", labels: dict | None = None, init: list[tuple[str, str]] = (),
        overhead: dict | None = None) -> dict:  # fmt: skip
    spec = {"nodeName": node,
            "containers": [{"name": f"c{i}", "resources": {"requests": {"cpu": c, "memory": m}}}
                           for i, (c, m) in enumerate(zip(cpu, memory))],
            "initContainers": [{"name": f"i{i}", "resources": {"requests": {"cpu": c, "memory": m}}}
                               for i, (c, m) in enumerate(init)]}  # fmt: skip
    if overhead:
        spec["overhead"] = overhead
    return {"metadata": {"name": name, "namespace": namespace, "labels": labels or {}}, "spec": spec,
            "status": {"phase": phase}}  # fmt: skip


def test_other_workloads_requests_are_taken_from_their_nodes_as_the_scheduler_counts_them():
    nodes = [node("a", cpu="4", memory="16Gi"), node("b", cpu="2", memory="8Gi"), node("down", ready="False")]
    ours = {MANAGED_BY: MANAGER}
    pods = [
        pod("web", "a", ["500m", "250m"], ["1Gi", "512Mi"]),  # containers summed: 750 m, 1536 MiB
        pod("batch", "b", ["100m"], ["128Mi"], init=[("1500m", "64Mi")]),  # its init container needs more CPU first
        pod("sandboxed", "b", ["100m"], ["100Mi"], overhead={"cpu": "250m", "memory": "120Mi"}),
        pod("done", "a", ["3"], ["8Gi"], phase="Succeeded"),  # finished: holds nothing
        pod("failed", "a", ["3"], ["8Gi"], phase="Failed"),
        pod("pending", None, ["3"], ["8Gi"], phase="Pending"),  # not bound yet: on no node
        pod("elsewhere", "down", ["1"], ["1Gi"]),  # on a node no pod of the tier goes on
        pod("mine", "a", ["2"], ["4Gi"], namespace="arcoord", labels=ours),  # arcoord's own: the ledger's
        pod("another-release", "a", ["1"], ["1Gi"], namespace="other", labels=ours),  # not this namespace's
    ]
    loads = {(n.cpu_m, n.memory_mib): n for n in node_loads(nodes, pods, EDGE, [], "arcoord")}
    a, b = loads[(4000, 16384)], loads[(2000, 8192)]
    assert len(loads) == 2
    assert (a.other_cpu_m, a.other_memory_mib) == (1750, 2560)
    assert (b.other_cpu_m, b.other_memory_mib) == (1500 + 350, 128 + 220)  # max(100, 1500) init; 100 + 250 overhead
    unknown = node_loads(nodes, None, EDGE, [], "arcoord")  # the pods may not be listed: nothing taken
    assert [(n.other_cpu_m, n.other_memory_mib) for n in unknown] == [(0, 0), (0, 0)]
