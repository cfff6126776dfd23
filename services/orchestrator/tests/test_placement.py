"""Placement: the cluster document, a device's demand, the ledger's accounting, and the policy's choices."""

from __future__ import annotations

import json

import pytest

from arcoord.orchestrator.placement import (
    DEFAULT_PROCESSING_MS,
    RETRY_AFTER_S,
    Capacity,
    Cluster,
    Demand,
    Kind,
    Ledger,
    NodeLoad,
    NodeRoom,
    PlacementError,
    demand_of,
    parse_clusters,
    place,
)

RESOURCES = {"decoder": (250, 128), "selector": (100, 128), "engine:vio": (500, 512),
             "engine:orbslam3-mono-inertial": (1000, 1024)}  # fmt: skip


def cluster(name: str, kind: str = "edge", rtt_ms: float = 5.0, cpu_m: int = 10_000, memory_mib: int = 10_000,
            max_devices: int | None = None) -> Cluster:  # fmt: skip
    return Cluster(name, Kind(kind), Capacity(cpu_m, memory_mib, max_devices), rtt_ms)


def demand(space: str = "lab", budget_ms: float = 100.0, processing_ms: float = 30.0, cpu_m: int = 1000,
           memory_mib: int = 1000) -> Demand:  # fmt: skip
    return Demand(space, cpu_m, memory_mib, budget_ms, processing_ms)


def placed(ledger: Ledger, clusters: list[Cluster], device: str, d: Demand) -> str:
    """Place ``d`` and record it; the cluster's name."""
    decision = place(d, clusters, ledger)
    assert decision.cluster is not None, decision.reason
    ledger.allocate(device, next(c for c in clusters if c.name == decision.cluster), d)
    return decision.cluster


# The cluster document


def test_a_document_lists_its_clusters_with_their_connection_fields():
    text = """
clusters:
  - {name: edge-a, kind: edge, rtt_ms: 4, capacity: {cpu_m: 32000, memory_mib: 65536, max_devices: 20},
     api_url: "https://edge-a:6443", token_file: /run/edge-a/token, ca_file: /run/edge-a/ca.crt, namespace: ar}
  - {name: cloud-1, kind: cloud, rtt_ms: 35.5, capacity: {cpu_m: 512000, memory_mib: 2097152}}
"""
    edge, cloud = parse_clusters(text)
    assert edge == Cluster("edge-a", Kind.EDGE, Capacity(32000, 65536, 20), 4, "https://edge-a:6443",
                           "/run/edge-a/token", "/run/edge-a/ca.crt", "ar")  # fmt: skip
    assert (cloud.kind, cloud.rtt_ms, cloud.capacity.max_devices, cloud.api_url) == ("cloud", 35.5, None, "")
    as_json = json.dumps([{"name": "c", "kind": "cloud", "rtt_ms": 1, "capacity": {"cpu_m": 1, "memory_mib": 1}}])
    assert [c.name for c in parse_clusters(as_json)] == ["c"]


GOOD = {"name": "edge-a", "kind": "edge", "rtt_ms": 4, "capacity": {"cpu_m": 1000, "memory_mib": 1000}}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"kind": "fog"}, "cluster 'edge-a': kind must be 'edge' or 'cloud', not 'fog'"),
        ({"capacity": {"cpu_m": -5, "memory_mib": 1000}}, "cluster 'edge-a': capacity.cpu_m must be a positive"),
        ({"capacity": {"cpu_m": 1000, "memory_mib": 0}}, "cluster 'edge-a': capacity.memory_mib must be a positive"),
        ({"capacity": {"cpu_m": True, "memory_mib": 1}}, "capacity.cpu_m must be a positive whole number"),
        ({"capacity": {"cpu_m": 1000, "memory_mib": 1, "max_devices": 0}}, "capacity.max_devices must be a positive"),
        ({"capacity": {"cpu_m": 1000}}, "clusters[0] (edge-a): capacity.memory_mib missing"),
        ({"capacity": {"cpu": 1000, "cpu_m": 1, "memory_mib": 1}}, "clusters[0] (edge-a): unknown capacity field cpu"),
        ({"capacity": "4 cores"}, "clusters[0] (edge-a): capacity must be a mapping"),
        ({"rtt_ms": -1}, "cluster 'edge-a': rtt_ms must be a number of milliseconds >= 0"),
        ({"rtt_ms": "fast"}, "cluster 'edge-a': rtt_ms must be a number"),
        ({"rtt": 4}, "clusters[0] (edge-a): unknown field rtt"),
        ({"name": "Edge_A"}, "cluster name 'Edge_A' must be 1-63 lower-case letters"),
        ({"namespace": 7}, "cluster 'edge-a': namespace must be a string"),
    ],
)
def test_a_bad_cluster_is_refused_naming_it_and_its_field(change, message):
    with pytest.raises(PlacementError) as error:
        parse_clusters({"clusters": [dict(GOOD, **change)]})
    assert message in str(error.value)


def test_a_cluster_without_a_required_field_is_refused_naming_the_field():
    entry = {k: v for k, v in GOOD.items() if k != "rtt_ms"}
    with pytest.raises(PlacementError, match=r"clusters\[0\] \(edge-a\): rtt_ms missing"):
        parse_clusters([entry])


def test_two_clusters_of_one_name_are_refused():
    with pytest.raises(PlacementError, match=r"clusters\[1\] \(edge-a\): the name 'edge-a' is taken by clusters\[0\]"):
        parse_clusters([GOOD, dict(GOOD, kind="cloud")])


@pytest.mark.parametrize(
    ("doc", "message"),
    [("clusters: [", "not valid YAML or JSON"), ("[]", "at least one cluster"), ({"edges": []}, "only 'clusters'"),
     ("[3]", r"clusters\[0\] must be a mapping")],
)  # fmt: skip
def test_a_malformed_document_is_refused(doc, message):
    with pytest.raises(PlacementError, match=message):
        parse_clusters(doc)


# A device's demand


def test_a_demand_sums_its_containers_and_waits_for_its_slowest_engine():
    d = demand_of("lab", ("vio", "orbslam3-mono-inertial"), 80, RESOURCES)
    assert (d.space, d.cpu_m, d.memory_mib, d.latency_budget_ms) == ("lab", 1850, 1792, 80.0)
    assert d.processing_ms == DEFAULT_PROCESSING_MS["decoder+selector"] + 25.0  # orbslam3-mono-inertial, not vio
    alone = demand_of("lab", (), 80, RESOURCES, processing_ms={"decoder+selector": 2.0})
    assert (alone.cpu_m, alone.memory_mib, alone.processing_ms) == (350, 256, 2.0)
    # the pod's own bus router (an authenticated bus) counts where the template has one
    routed = demand_of("lab", ("vio", "orbslam3-mono-inertial"), 80, {**RESOURCES, "router": (50, 64)})
    assert (routed.cpu_m, routed.memory_mib) == (1900, 1856)


def test_a_demand_names_what_it_lacks():
    with pytest.raises(PlacementError, match="no resource requests for engine:direct"):
        demand_of("lab", ("direct",), 80, RESOURCES)
    with pytest.raises(PlacementError, match="no processing time for vio"):
        demand_of("lab", ("vio",), 80, RESOURCES, processing_ms={"decoder+selector": 5.0})
    with pytest.raises(PlacementError, match="latency budget must be a positive number"):
        demand_of("lab", ("vio",), 0, RESOURCES)


# The policy


def test_a_tight_budget_goes_to_the_edge_and_a_loose_one_to_the_cloud():
    clusters = [cluster("edge-a", "edge", 5), cluster("cloud-1", "cloud", 40)]
    tight = place(demand(budget_ms=50), clusters, Ledger())
    assert tight.cluster == "edge-a" and "(edge)" in tight.reason
    loose = place(demand(budget_ms=70), clusters, Ledger())  # 40 + 30 fits exactly
    assert loose.cluster == "cloud-1" and "70 ms budget with 40 ms rtt + 30 ms processing" in loose.reason


def test_a_space_stays_on_the_edge_cluster_of_its_global_map_even_when_the_cloud_fits():
    clusters = [cluster("edge-a", "edge", 5), cluster("cloud-1", "cloud", 40)]
    ledger = Ledger()
    ledger.set_globalmap("lab", "edge-a")
    decision = place(demand(budget_ms=150), clusters, ledger)
    assert decision.cluster == "edge-a" and "keeps space lab with its global map" in decision.reason
    assert place(demand("other", budget_ms=150), clusters, ledger).cluster == "cloud-1"


def test_a_space_stays_with_its_devices_over_a_cluster_with_more_room():
    clusters = [cluster("cloud-1", "cloud", 40, cpu_m=100_000), cluster("cloud-2", "cloud", 40, cpu_m=5_000)]
    ledger = Ledger()
    ledger.allocate("lab/p1", clusters[1], demand())
    decision = place(demand(), clusters, ledger)
    assert decision.cluster == "cloud-2" and "1 of its devices" in decision.reason


def test_the_budget_outranks_the_space():
    clusters = [cluster("edge-a", "edge", 5), cluster("cloud-1", "cloud", 40)]
    ledger = Ledger()
    ledger.set_globalmap("lab", "cloud-1")
    assert place(demand(budget_ms=50), clusters, ledger).cluster == "edge-a"


def test_a_full_home_sends_the_device_to_another_cluster_of_its_space_first():
    clusters = [cluster("edge-a", cpu_m=1000), cluster("edge-b"), cluster("edge-c", cpu_m=50_000)]
    ledger = Ledger()
    ledger.set_globalmap("lab", "edge-a")
    ledger.allocate("lab/p1", clusters[0], demand())  # edge-a is full now
    ledger.allocate("lab/p2", clusters[1], demand())
    assert place(demand(), clusters, ledger).cluster == "edge-b"


def test_a_full_cluster_sends_the_device_to_the_next():
    clusters = [cluster("edge-a", cpu_m=1500), cluster("edge-b", cpu_m=1200)]
    ledger = Ledger()
    assert placed(ledger, clusters, "x/p1", demand("x")) == "edge-a"  # most free CPU
    assert placed(ledger, clusters, "y/p1", demand("y")) == "edge-b"


def test_equal_clusters_are_chosen_by_name():
    clusters = [cluster("edge-b"), cluster("edge-a")]
    assert place(demand(), clusters, Ledger()).cluster == "edge-a"


def test_a_device_cap_and_memory_count_as_room():
    clusters = [cluster("edge-a", max_devices=1), cluster("edge-b", memory_mib=500), cluster("edge-c", cpu_m=2000)]
    ledger = Ledger()
    assert placed(ledger, clusters, "x/p1", demand("x")) == "edge-a"
    assert placed(ledger, clusters, "y/p1", demand("y")) == "edge-c"  # edge-a holds its one device, edge-b lacks MiB


def test_full_everywhere_is_refused_with_a_retry():
    clusters = [cluster("edge-a", cpu_m=1000, max_devices=1), cluster("cloud-1", "cloud", 40, cpu_m=1500)]
    ledger = Ledger()
    placed(ledger, clusters, "x/p1", demand("x", budget_ms=150))
    placed(ledger, clusters, "y/p1", demand("y", budget_ms=150))
    decision = place(demand("z", budget_ms=150), clusters, ledger)
    assert decision.cluster is None and decision.retry_after_s == RETRY_AFTER_S
    assert decision.refusals == {"edge-a": "full: 0 m CPU, 9000 MiB, room for 0 devices free",
                                 "cloud-1": "full: 500 m CPU, 9000 MiB free"}  # fmt: skip
    assert decision.reason.startswith("no cluster can take it now (1000 m CPU, 1000 MiB, 30 ms processing): edge-a:")


def test_a_budget_no_cluster_meets_is_refused_for_good():
    clusters = [cluster("edge-a", "edge", 5), cluster("cloud-1", "cloud", 40, cpu_m=500)]
    decision = place(demand(budget_ms=30), clusters, Ledger())
    assert decision.cluster is None and decision.retry_after_s is None
    assert decision.refusals["edge-a"] == "budget: 5 ms rtt + 30 ms processing > 30 ms"
    assert decision.reason.startswith("no cluster can ever take it as configured")
    too_big = place(demand(budget_ms=100), [clusters[1]], Ledger())
    assert too_big.retry_after_s is None and too_big.refusals == {"cloud-1": "too small: 500 m CPU, 10000 MiB in all"}


def test_an_unreachable_cluster_is_skipped_and_waited_for():
    clusters = [cluster("edge-a", "edge", 5), cluster("cloud-1", "cloud", 40)]
    assert place(demand(budget_ms=100), clusters, Ledger(), reachable={"edge-a"}).cluster == "edge-a"
    ledger = Ledger()
    ledger.set_globalmap("lab", "edge-a")
    assert place(demand(budget_ms=100), clusters, ledger, reachable={"cloud-1"}).cluster == "cloud-1"
    decision = place(demand(budget_ms=100), clusters, Ledger(), reachable=set(), retry_after_s=5.0)
    assert decision.cluster is None and decision.retry_after_s == 5.0
    assert decision.refusals == {"edge-a": "unreachable", "cloud-1": "unreachable"}


# The ledger


def test_release_gives_back_what_allocate_took():
    edge = cluster("edge-a", cpu_m=3000, memory_mib=4000, max_devices=3)
    ledger = Ledger()
    ledger.allocate("lab/p1", edge, demand(cpu_m=1000, memory_mib=1500))
    ledger.allocate("lab/p2", edge, demand(cpu_m=1200, memory_mib=500))
    assert ledger.free(edge) == Capacity(800, 2000, 1)
    assert ledger.usage("edge-a").devices == 2 and ledger.cluster_of("lab/p2") == "edge-a"
    assert ledger.clusters_of("lab") == {"edge-a": 2}
    assert ledger.release("lab/p1") == "edge-a"
    assert ledger.free(edge) == Capacity(1800, 3500, 2)
    ledger.release("lab/p2")
    assert ledger.free(edge) == Capacity(3000, 4000, 3) and ledger.clusters_of("lab") == {}
    assert ledger.cluster_of("lab/p2") is None and ledger.homes("lab") == []


def test_the_ledger_refuses_a_double_allocation_an_overflow_and_an_unknown_release():
    edge = cluster("edge-a", cpu_m=1500)
    ledger = Ledger()
    ledger.allocate("lab/p1", edge, demand())
    with pytest.raises(PlacementError, match="lab/p1 is placed already, on edge-a"):
        ledger.allocate("lab/p1", edge, demand())
    with pytest.raises(PlacementError, match="lab/p2 does not fit on edge-a: it needs 1000 m CPU .* 500 m and"):
        ledger.allocate("lab/p2", edge, demand())
    with pytest.raises(PlacementError, match="lab/p3 is not placed"):
        ledger.release("lab/p3")
    assert ledger.usage("edge-a").cpu_m == 1000


def test_homes_rank_the_global_map_then_the_most_devices():
    a, b, c = cluster("edge-a"), cluster("edge-b"), cluster("edge-c")
    ledger = Ledger()
    ledger.allocate("lab/p1", a, demand())
    for device in ("lab/p2", "lab/p3"):
        ledger.allocate(device, b, demand())
    assert ledger.homes("lab") == ["edge-b", "edge-a"]
    ledger.set_globalmap("lab", c.name)
    assert ledger.homes("lab") == ["edge-c", "edge-b", "edge-a"]
    ledger.set_globalmap("lab", None)
    assert ledger.globalmap_of("lab") is None


def test_a_global_map_holds_its_requests_on_its_cluster_until_it_moves_or_goes():
    a, b = cluster("edge-a", cpu_m=2000), cluster("edge-b", cpu_m=2000)
    ledger = Ledger()
    map_demand = demand(cpu_m=1500, budget_ms=float("inf"), processing_ms=0.0)
    ledger.set_globalmap("lab", a.name, map_demand)
    assert ledger.usage("edge-a").cpu_m == 1500 and ledger.usage("edge-a").devices == 0
    assert not ledger.fits(demand(cpu_m=1000), a)  # the map's 1.5 cores leave no room for a device of 1
    assert placed(ledger, [a, b], "lab/p1", demand(cpu_m=1000)) == "edge-b"
    ledger.set_globalmap("lab", b.name, map_demand)  # moved: held on edge-b now, edge-a free again
    assert ledger.usage("edge-a").cpu_m == 0 and ledger.usage("edge-b").cpu_m == 2500
    assert ledger.free(b).cpu_m == -500  # counted even where it no longer fits
    ledger.set_globalmap("lab", None)
    assert ledger.usage("edge-b").cpu_m == 1000 and ledger.globalmap_of("lab") is None


def test_what_the_nodes_hold_cuts_the_room_and_asks_to_come_again():
    edge, cloud = cluster("edge-a", cpu_m=10_000), cluster("cloud-b", "cloud", rtt_ms=40.0, cpu_m=10_000)
    ledger = Ledger()
    # The cloud's nodes hold 1.5 CPU now (the configured 10 do not matter): one device, then it is full.
    room = {"cloud-b": NodeRoom.of([(1000, 32_000), (500, 32_000)])}
    assert room["cloud-b"].total == Capacity(1500, 64_000) and room["cloud-b"].count == 2
    assert place(demand(), [edge, cloud], ledger, room=room).cluster == "cloud-b"
    ledger.allocate("d1", cloud, demand())
    decision = place(demand(), [edge, cloud], ledger, room=room)
    assert decision.cluster == "edge-a" and "no cloud cluster can take it now" in decision.reason
    # With the edge's nodes gone too, the refusal says what the nodes hold and to come again.
    room["edge-a"] = NodeRoom.of([])
    refused = place(demand(), [edge, cloud], ledger, room=room)
    assert refused.cluster is None and refused.retry_after_s == RETRY_AFTER_S
    assert refused.refusals == {
        "edge-a": "no node: no schedulable node holds the pod alone (it has none of its tier)",
        "cloud-b": "full: 500 m CPU, 9000 MiB free (its schedulable nodes hold 1500 m, 64000 MiB)",  # 10000 configured
    }
    # More nodes than configured: the configured capacity still caps the room.
    many = {"edge-a": NodeRoom.of([(64_000, 64_000)])}
    assert place(demand(cpu_m=10_500), [edge], Ledger(), room=many).cluster is None
    # Without a figure for a cluster, its configured capacity alone counts.
    assert place(demand(cpu_m=9_000), [edge], Ledger(), room={}).cluster == "edge-a"


def test_a_pod_must_fit_one_node_not_only_their_sum():
    edge = cluster("edge-a", cpu_m=10_000)
    room = {"edge-a": NodeRoom.of([(2000, 8192), (2000, 8192), (1000, 16_384)])}  # 5 CPU in all
    assert room["edge-a"].sizes == ((2000, 8192), (1000, 16_384))
    assert place(demand(cpu_m=2000, memory_mib=8000), [edge], Ledger(), room=room).cluster == "edge-a"
    for too_big in (demand(cpu_m=3000, memory_mib=1000), demand(cpu_m=1500, memory_mib=9000)):  # no node has both
        refused = place(too_big, [edge], Ledger(), room=room)
        assert refused.cluster is None and refused.retry_after_s == RETRY_AFTER_S  # a bigger node may join
        assert refused.refusals["edge-a"] == "no node: no schedulable node holds the pod alone (the largest holds " \
                                             "2000 m, 8192 MiB)"
    # Bigger than the configured capacity: never, whatever the nodes.
    assert place(demand(cpu_m=12_000), [edge], Ledger(), room=room).retry_after_s is None


def test_the_nodes_room_ranks_clusters_of_a_kind():
    big, small = cluster("cloud-a", "cloud", cpu_m=20_000), cluster("cloud-b", "cloud", cpu_m=10_000)
    assert place(demand(), [big, small], Ledger()).cluster == "cloud-a"  # most free CPU configured
    nodes = {"cloud-a": NodeRoom.of([(4_000, 64_000)]), "cloud-b": NodeRoom.of([(8_000, 64_000)])}
    assert place(demand(), [big, small], Ledger(), room=nodes).cluster == "cloud-b"  # most free on its nodes


def test_other_workloads_on_the_nodes_take_their_room():
    edge = cluster("edge-a", cpu_m=10_000)
    # Two 4-CPU nodes; other workloads request 3.5 CPU of one and 1 CPU of the other.
    room = {"edge-a": NodeRoom.of([NodeLoad(4000, 16_384, 3500, 4096), NodeLoad(4000, 16_384, 1000, 1024)])}
    assert room["edge-a"].total == Capacity(3500, 27_648) and room["edge-a"].others == Capacity(4500, 5120)
    assert room["edge-a"].sizes == ((3000, 15_360),)  # the other node (500 m, 12288 MiB) is beaten in both
    assert place(demand(cpu_m=3000), [edge], Ledger(), room=room).cluster == "edge-a"
    wide = place(demand(cpu_m=3200), [edge], Ledger(), room=room)  # 3.5 CPU free in all, on no one node
    assert wide.cluster is None and wide.retry_after_s == RETRY_AFTER_S
    assert wide.refusals["edge-a"] == ("no node: no schedulable node holds the pod alone (the largest holds 3000 m, "
                                       "15360 MiB beside other workloads)")  # fmt: skip
    ledger = Ledger()
    ledger.allocate("d1", edge, demand(cpu_m=3000))
    full = place(demand(cpu_m=1000), [edge], ledger, room=room)
    assert full.refusals["edge-a"] == ("full: 500 m CPU, 9000 MiB free (its schedulable nodes hold 3500 m, 27648 MiB "
                                       "beside other workloads' 4500 m, 5120 MiB)")  # fmt: skip
    # Many nodes of a few shapes: the sizes to look through stay few.
    many = NodeRoom.of([NodeLoad(4000, 16_384, i % 3 * 1000, 0) for i in range(1000)])
    assert many.count == 1000 and many.sizes == ((4000, 16_384),)


def test_a_pod_needs_a_node_with_room_beside_the_pods_on_it_now():
    edge, cloud = cluster("edge-a", cpu_m=10_000), cluster("cloud-b", "cloud", rtt_ms=40.0, cpu_m=10_000)
    nodes = NodeRoom.of([NodeLoad(4000, 16_384, name="n0"), NodeLoad(4000, 16_384, name="n1")])
    ledger = Ledger()
    for i in range(4):  # 1.5 CPU each, two on each node: 3 CPU of 8 free in all, but 1 CPU on each node
        ledger.allocate(f"d{i}", edge, demand(cpu_m=1500, budget_ms=40.0))
    room = {"edge-a": nodes.less({"n0": (3000, 2000), "n1": (3000, 2000)})}
    assert room["edge-a"].now == ((1000, 14_384),) and nodes.now is None
    refused = place(demand(cpu_m=1500, budget_ms=40.0), [edge], ledger, room=room)
    assert refused.cluster is None and refused.retry_after_s == RETRY_AFTER_S  # a pod goes, room comes back
    assert refused.refusals["edge-a"] == ("no room: no schedulable node has room for the pod beside arcoord's pods "
                                          "on it (the roomiest has 1000 m, 14384 MiB left)")  # fmt: skip
    # A budget the cloud meets goes there instead; one that fits a node's 1000 m stays.
    assert place(demand(cpu_m=1500), [edge, cloud], ledger, room=room).cluster == "cloud-b"
    assert place(demand(cpu_m=1000, budget_ms=40.0), [edge], ledger, room=room).cluster == "edge-a"
    # Not told what the nodes run: the totals alone count.
    assert place(demand(cpu_m=1500, budget_ms=40.0), [edge], ledger, room={"edge-a": nodes}).cluster == "edge-a"
