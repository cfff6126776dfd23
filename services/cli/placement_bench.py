"""``arcoord bench placement``: the placement core alone (no cluster): how long a decision takes, how well it packs.

Latency: ``--devices`` devices registered over one edge and one cloud cluster, then ``--decisions`` further
decisions timed one by one; each is recorded and an earlier device leaves, so the count stays at ``--devices``.

Simulation: ``--sim-devices`` devices over ``--edges`` edge and ``--clouds`` cloud clusters of seeded random size
and rtt, in spaces of 1-8 devices that join over the run (each device leaves again after an arrival with chance
``--departures``). Every device is placed by the policy and, on its own ledger, by a first-fit oracle: the first
cluster in a fixed order with room and budget, blind to spaces and to edge or cloud. The oracle runs in two orders,
edges first (as a cluster file lists them) and clouds first. Checked: no cluster over capacity, every device placed
within its budget or refused with a reason. JSON, and a PNG beside it.
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from pathlib import Path

import numpy as np

from arcoord.cli import reporting

# The pipeline pod's requests of the Helm chart (helm/arcoord/values.yaml, pipeline.*.resources.requests):
# (cpu_m, memory_mib) per container.
CHART_REQUESTS: dict[str, tuple[int, int]] = {
    "decoder": (250, 128),
    "selector": (100, 128),
    "engine:orbslam3-mono-inertial": (1000, 1024),
    "engine:orbslam3-mono": (1000, 1024),
    "engine:vio": (500, 512),
    "engine:direct": (500, 512),
}

# How often each engine preset is asked for: the default (ORB-SLAM3 inertial) most, then the pair the selector
# switches between; "none" stands for the transport-only test devices.
PRESET_MIX: dict[str, float] = {
    "orbslam3-mono-inertial": 0.35,
    "orbslam3+vio": 0.25,
    "vio": 0.20,
    "orbslam3-mono": 0.10,
    "direct": 0.05,
    "none": 0.05,
}

BUDGET_MS = (30.0, 150.0)  # a space's end-to-end budget, uniform: one frame at 30 FPS to past the display's 100 ms
EDGE_RTT_MS, CLOUD_RTT_MS = (2.0, 10.0), (20.0, 60.0)
SPACE_DEVICES = (1, 8)
LATENCY_TARGET_MS = 5.0
ORACLE_SHARE_TARGET = 0.98


def add_parser(sub) -> None:
    p = sub.add_parser("placement", help="the placement core: decision latency and packing against a first-fit oracle")
    p.add_argument("--devices", type=int, default=1000, help="devices registered before the timed decisions")
    p.add_argument("--decisions", type=int, default=10_000, help="timed decisions over one edge and one cloud")
    p.add_argument("--sim-devices", type=int, default=10_000)
    p.add_argument("--edges", type=int, default=50, help="edge clusters of the simulation")
    p.add_argument("--clouds", type=int, default=3, help="cloud clusters of the simulation")
    p.add_argument("--departures", type=float, default=0.0, help="chance that a device leaves after each arrival")
    p.add_argument("--seed", type=int, default=23)
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None, help="PNG (default: beside the JSON)")
    p.set_defaults(func=run_placement_bench)


def make_demands(rng: np.random.Generator, count: int) -> list:
    """``count`` device demands in arrival order: spaces of 1-8 devices, each space joining over a short while."""
    from arcoord.orchestrator.backends.base import ENGINE_PRESETS, engines_of
    from arcoord.orchestrator.placement import demand_of

    presets = [p for p in PRESET_MIX if p in ENGINE_PRESETS]
    weights = np.array([PRESET_MIX[p] for p in presets])
    arrivals: list[tuple[float, str, int, float]] = []
    space = 0
    while len(arrivals) < count:
        start, budget_ms = rng.random(), round(float(rng.uniform(*BUDGET_MS)), 1)  # the space's app sets the budget
        for k in range(int(rng.integers(SPACE_DEVICES[0], SPACE_DEVICES[1] + 1))):
            arrivals.append((start + 0.002 * k + 0.002 * rng.random(), f"s{space:05d}", k, budget_ms))
        space += 1
    arrivals = sorted(arrivals[:count])
    chosen = rng.choice(len(presets), size=count, p=weights / weights.sum())
    return [(f"{s}/p{k}", demand_of(s, engines_of(presets[i]), b, CHART_REQUESTS))
            for (_, s, k, b), i in zip(arrivals, chosen)]  # fmt: skip


def make_clusters(rng: np.random.Generator, edges: int, clouds: int) -> list:
    """Edge clusters of 16-64 cores and 1-2 GiB a core (half capped at 10-40 devices); clouds of 2,500-4,500 cores."""
    from arcoord.orchestrator.placement import Capacity, Cluster, Kind

    clusters = []
    for i in range(edges):
        cores = int(rng.integers(16, 65))
        cap = int(rng.integers(10, 41)) if rng.random() < 0.5 else None
        capacity = Capacity(cores * 1000, cores * int(rng.integers(1024, 2049)), cap)
        clusters.append(Cluster(f"edge-{i:02d}", Kind.EDGE, capacity, round(float(rng.uniform(*EDGE_RTT_MS)), 2)))
    for i in range(clouds):
        cores = int(rng.integers(2500, 4501))
        clusters.append(Cluster(f"cloud-{i}", Kind.CLOUD, Capacity(cores * 1000, cores * 2048),
                                round(float(rng.uniform(*CLOUD_RTT_MS)), 2)))  # fmt: skip
    return clusters


def quantiles_ms(samples_ns: list[int]) -> dict:
    if not samples_ns:
        return {}
    a = np.asarray(samples_ns, dtype=float) / 1e6
    return {"n": len(a), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "mean": float(a.mean()),
            "over_5ms": int((a >= LATENCY_TARGET_MS).sum())}  # fmt: skip


class GcPauses:
    """The interpreter's full collections while it is entered: they stop a decision midway and set its max."""

    def __enter__(self):
        self.pauses_ms: list[float] = []
        self._start_ns = 0
        gc.callbacks.append(self._note)
        return self

    def __exit__(self, *exc):
        gc.callbacks.remove(self._note)

    def _note(self, phase: str, info: dict) -> None:
        if info["generation"] != 2:
            return
        if phase == "start":
            self._start_ns = time.perf_counter_ns()
        else:
            self.pauses_ms.append((time.perf_counter_ns() - self._start_ns) / 1e6)

    def summary(self) -> dict:
        return {"full_collections": len(self.pauses_ms), "max_ms": max(self.pauses_ms, default=0.0)}


def bench_latency(rng: np.random.Generator, devices: int, decisions: int) -> tuple[dict, list[int]]:
    from arcoord.orchestrator.placement import Capacity, Cluster, Kind, Ledger, place

    # Room for every device at once: the decision's cost is timed here, not refusals.
    clusters = [Cluster("edge-0", Kind.EDGE, Capacity(4_000_000, 4_000_000), 5.0),
                Cluster("cloud-0", Kind.CLOUD, Capacity(8_000_000, 8_000_000), 40.0)]  # fmt: skip
    by_name = {c.name: c for c in clusters}
    demands = iter(make_demands(rng, 2 * devices + decisions))
    ledger, present = Ledger(), []
    while len(present) < devices:  # budgets no cluster meets are refused: draw until enough are registered
        device, demand = next(demands)
        decision = place(demand, clusters, ledger)
        if decision.cluster is not None:
            ledger.allocate(device, by_name[decision.cluster], demand)
            present.append(device)
    samples_ns, outcomes = [], {"edge": 0, "cloud": 0, "refused": 0}
    leaving = rng.integers(0, 1 << 62, size=decisions)
    for (device, demand), r in zip(demands, leaving):
        t0 = time.perf_counter_ns()
        decision = place(demand, clusters, ledger)
        samples_ns.append(time.perf_counter_ns() - t0)
        if decision.cluster is None:
            outcomes["refused"] += 1
            continue
        outcomes[by_name[decision.cluster].kind.value] += 1
        ledger.allocate(device, by_name[decision.cluster], demand)
        present.append(device)
        i = int(r % len(present))
        present[i], present[-1] = present[-1], present[i]
        ledger.release(present.pop())
    report = {"clusters": [{"name": c.name, "kind": c.kind.value, "rtt_ms": c.rtt_ms, "cpu_m": c.capacity.cpu_m}
                           for c in clusters],
              "devices_registered": len(present), "decisions": decisions, "outcomes": outcomes,
              "decision_ms": quantiles_ms(samples_ns),
              "target_p99_under_5ms": quantiles_ms(samples_ns)["p99"] < LATENCY_TARGET_MS}  # fmt: skip
    return report, samples_ns


def first_fit(order: list, ledger, demand):
    """The first cluster of ``order`` with room and budget for ``demand`` (None: none)."""
    for cluster in order:
        if cluster.rtt_ms + demand.processing_ms <= demand.latency_budget_ms and ledger.fits(demand, cluster):
            return cluster
    return None


def use_of(cluster, sums: list[int]) -> float:
    """The share of its tightest resource (CPU, memory or device count) that a cluster has given out."""
    cap = cluster.capacity
    return max(sums[0] / cap.cpu_m, sums[1] / cap.memory_mib, sums[2] / (cap.max_devices or float("inf")))


def simulate(rng: np.random.Generator, args: argparse.Namespace) -> tuple[dict, list[int], dict]:
    from arcoord.orchestrator.placement import Kind, Ledger, place

    clusters = make_clusters(rng, args.edges, args.clouds)
    by_name = {c.name: c for c in clusters}
    demands = make_demands(rng, args.sim_devices)
    orders = {"edges_first": clusters, "clouds_first": sorted(clusters, key=lambda c: (c.kind != Kind.CLOUD, c.name))}
    ledgers = {"policy": Ledger(), **{name: Ledger() for name in orders}}
    # Our own sums of what each cluster holds, so that the capacity check does not trust the ledger it checks.
    held = {name: {c.name: [0, 0, 0] for c in clusters} for name in ledgers}
    placed = {name: 0 for name in ledgers}
    placed_kind = {name: {"edge": 0, "cloud": 0} for name in ledgers}
    refusals = {"retry": 0, "never": 0, "without_reason": 0}
    out_of_budget, over_capacity, edge_but_cloud_fit = 0, 0, 0
    cloud_best_ms = min((c.rtt_ms for c in clusters if c.kind == Kind.CLOUD), default=float("inf"))
    samples_ns, refused_ns = [], []
    present: list[str] = []
    demand_of_device = dict(demands)
    leaves = rng.random(len(demands)) < args.departures
    leaving = rng.integers(0, 1 << 62, size=len(demands))

    def record(who: str, device: str, cluster, demand) -> None:
        nonlocal over_capacity
        ledgers[who].allocate(device, cluster, demand)
        sums = held[who][cluster.name]
        sums[0] += demand.cpu_m
        sums[1] += demand.memory_mib
        sums[2] += 1
        cap = cluster.capacity
        if sums[0] > cap.cpu_m or sums[1] > cap.memory_mib or sums[2] > (cap.max_devices or sums[2]):
            over_capacity += 1
        placed[who] += 1
        placed_kind[who][cluster.kind.value] += 1

    for n, (device, demand) in enumerate(demands):
        t0 = time.perf_counter_ns()
        decision = place(demand, clusters, ledgers["policy"])
        elapsed_ns = time.perf_counter_ns() - t0
        samples_ns.append(elapsed_ns)
        if decision.cluster is None:
            refused_ns.append(elapsed_ns)
            refusals["retry" if decision.retry_after_s is not None else "never"] += 1
            refusals["without_reason"] += not (decision.reason and decision.refusals)
        else:
            cluster = by_name[decision.cluster]
            out_of_budget += cluster.rtt_ms + demand.processing_ms > demand.latency_budget_ms
            edge_but_cloud_fit += cluster.kind == Kind.EDGE and cloud_best_ms + demand.processing_ms <= \
                demand.latency_budget_ms  # fmt: skip
            if ledgers["policy"].globalmap_of(demand.space) is None:
                ledgers["policy"].set_globalmap(demand.space, cluster.name)  # where its first device lands
            record("policy", device, cluster, demand)
        for name, order in orders.items():
            chosen = first_fit(order, ledgers[name], demand)
            if chosen is not None:
                record(name, device, chosen, demand)
        present.append(device)
        if leaves[n]:
            i = int(leaving[n] % len(present))
            present[i], present[-1] = present[-1], present[i]
            gone = present.pop()
            for name, ledger in ledgers.items():
                if ledger.cluster_of(gone) is not None:
                    cluster = ledger.release(gone)
                    d = demand_of_device[gone]
                    sums = held[name][cluster]
                    sums[0] -= d.cpu_m
                    sums[1] -= d.memory_mib
                    sums[2] -= 1

    def together(ledger) -> float | None:
        spaces = {d.space for _, d in demands}
        split = [len(ledger.clusters_of(s)) for s in spaces if sum(ledger.clusters_of(s).values()) >= 2]
        return sum(1 for k in split if k == 1) / len(split) if split else None

    oracle_best = max(placed["edges_first"], placed["clouds_first"])
    total_cpu_m = sum(d.cpu_m for _, d in demands)
    report = {
        "clusters": {"edge": args.edges, "cloud": args.clouds,
                     "edge_cpu_m": sum(c.capacity.cpu_m for c in clusters if c.kind == Kind.EDGE),
                     "cloud_cpu_m": sum(c.capacity.cpu_m for c in clusters if c.kind == Kind.CLOUD),
                     "edge_capped": sum(c.capacity.max_devices is not None for c in clusters)},
        "devices": len(demands), "departures": int(leaves.sum()), "present_at_end": len(present),
        "demand_over_capacity_cpu": total_cpu_m / sum(c.capacity.cpu_m for c in clusters),
        "placed": placed, "placed_by_kind": placed_kind,
        "share_of_oracle": {name: placed["policy"] / placed[name] if placed[name] else None for name in orders},
        "share_of_best_oracle": placed["policy"] / oracle_best if oracle_best else None,
        "refused": refusals,
        "space_on_one_cluster": {name: together(ledger) for name, ledger in ledgers.items()},
        "edge_devices_a_cloud_could_serve": edge_but_cloud_fit,
        "max_use": {name: max(use_of(by_name[c], s) for c, s in h.items()) for name, h in held.items()},
        "decision_ms": quantiles_ms(samples_ns), "refusal_ms": quantiles_ms(refused_ns),
        "checks": {"no_cluster_over_capacity": over_capacity == 0, "placed_within_budget": out_of_budget == 0,
                   "every_refusal_has_a_reason": refusals["without_reason"] == 0},
    }  # fmt: skip
    report["targets"] = {
        "share_of_best_oracle_at_least_98pct": (report["share_of_best_oracle"] or 0) >= ORACLE_SHARE_TARGET,
        "decision_p99_under_5ms": report["decision_ms"]["p99"] < LATENCY_TARGET_MS,
    }
    use = {name: sorted((use_of(by_name[c], s) for c, s in h.items()), reverse=True) for name, h in held.items()}
    return report, samples_ns, use


def run_placement_bench(args: argparse.Namespace) -> int:
    if min(args.devices, args.decisions, args.sim_devices, args.edges + args.clouds) < 1:
        raise SystemExit("--devices, --decisions, --sim-devices and --edges + --clouds must be at least 1")
    if not 0 <= args.departures < 1:
        raise SystemExit("--departures must be in [0, 1)")
    t0 = time.perf_counter()
    with GcPauses() as pauses:
        latency, latency_ns = bench_latency(np.random.default_rng(args.seed), args.devices, args.decisions)
    latency["gc"] = pauses.summary()
    with GcPauses() as pauses:
        sim, sim_ns, use = simulate(np.random.default_rng(args.seed + 1), args)
    sim["gc"] = pauses.summary()
    report = {"benchmark": "placement", "command": reporting.command_line("placement", args),
              "machine": reporting.machine(), "seed": args.seed, "latency": latency, "simulation": sim,
              "wall_s": round(time.perf_counter() - t0, 2)}  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    plot_path = plot(report, latency_ns, sim_ns, use, args.plot or args.json.with_suffix(".png"))
    lat, sd = latency["decision_ms"], sim["decision_ms"]
    print(f"latency, {latency['devices_registered']} devices over 2 clusters: p50 {lat['p50']:.3f} ms, "
          f"p95 {lat['p95']:.3f} ms, p99 {lat['p99']:.3f} ms, max {lat['max']:.2f} ms "
          f"({'meets' if latency['target_p99_under_5ms'] else 'misses'} the 5 ms p99 target)")  # fmt: skip
    print(f"simulation, {sim['devices']} devices over {args.edges} edge + {args.clouds} cloud clusters "
          f"(demand {sim['demand_over_capacity_cpu']:.2f}x their CPU): placed {sim['placed']['policy']}, first-fit "
          f"edges first {sim['placed']['edges_first']}, clouds first {sim['placed']['clouds_first']}: "
          f"{100 * (sim['share_of_best_oracle'] or 0):.1f} % of the better oracle; refused "
          f"{sim['refused']['retry']} for now, {sim['refused']['never']} for good; decision p99 {sd['p99']:.3f} ms, "
          f"max {sd['max']:.2f} ms ({sd['over_5ms']} over 5 ms; longest full GC {sim['gc']['max_ms']:.1f} ms)"
          )  # fmt: skip
    together = sim["space_on_one_cluster"]
    print(f"spaces on one cluster: policy {100 * (together['policy'] or 0):.0f} %, first-fit edges first "
          f"{100 * (together['edges_first'] or 0):.0f} %, clouds first {100 * (together['clouds_first'] or 0):.0f} %")
    failed = [name for name, ok in sim["checks"].items() if not ok]
    print(f"checks: {'all passed' if not failed else 'FAILED ' + ', '.join(failed)}; {report['wall_s']:.1f} s")
    print(f"wrote {args.json} and {plot_path}")
    return 1 if failed else 0


def plot(report: dict, latency_ns: list[int], sim_ns: list[int], use: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4.5))
    sim = report["simulation"]
    for samples, label in ((latency_ns, f"{report['latency']['devices_registered']} devices, 2 clusters"),
                           (sim_ns, f"{sim['devices']} devices, {sum(sim['clusters'][k] for k in ('edge', 'cloud'))} "
                                    "clusters")):  # fmt: skip
        ms = np.sort(np.asarray(samples, dtype=float) / 1e6)
        ax1.plot(ms, np.arange(1, len(ms) + 1) / len(ms), label=label)
    ax1.axvline(LATENCY_TARGET_MS, color="k", linestyle="--", linewidth=1, label="5 ms target")
    ax1.set_xscale("log")
    ax1.set_xlabel("decision time (ms)")
    ax1.set_ylabel("share of decisions")
    ax1.set_title("decision latency")
    ax1.legend(loc="lower right")
    names = ["policy", "edges_first", "clouds_first"]
    edge = [sim["placed_by_kind"][n]["edge"] for n in names]
    cloud = [sim["placed_by_kind"][n]["cloud"] for n in names]
    labels = ["policy", "first-fit\nedges first", "first-fit\nclouds first"]
    ax2.bar(labels, edge, label="on edge")
    ax2.bar(labels, cloud, bottom=edge, label="on cloud")
    ax2.axhline(sim["devices"], color="k", linestyle="--", linewidth=1, label="devices")
    ax2.set_ylabel("devices placed")
    ax2.set_title(f"{sim['devices']} devices: placed (demand {sim['demand_over_capacity_cpu']:.2f}x CPU)")
    ax2.set_ylim(0, 1.25 * sim["devices"])
    ax2.legend(loc="upper right", ncols=3)
    for n in names:
        ax3.plot(np.arange(1, len(use[n]) + 1), use[n], label=n.replace("_", " "))
    ax3.axhline(1.0, color="k", linestyle="--", linewidth=1)
    ax3.set_xlabel("cluster, by use")
    ax3.set_ylabel("share given out of its tightest resource, at the end")
    ax3.set_title("cluster use")
    ax3.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
