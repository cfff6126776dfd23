"""``arcoord bench kubernetes``: the kubernetes backend against a real control plane on loopback.

etcd, kube-apiserver, kube-scheduler and kube-controller-manager (1.20.2, ``make kube``) start in a temporary
folder with an edge and a cloud node; no kubelet can run here, so ``arcoord.orchestrator.kubetesting.Kubelet``
plays its part (it reports bound pods running and ready every ``--kubelet-period-s``, and removes deleted ones).
The chart is rendered by Helm for that cluster and its templates given to the backend. Measured: per device,
registration to its pod bound to a node by the real scheduler (seen by a watch of the pods), and to the pod reported
ready (what ``POST /v1/devices?wait=true`` waits for, the kubelet's part's polling included); a restarted
backend's rebuild of every device from the cluster; deletion of every device until the garbage collector and the
kubelet's part removed their pods. JSON, and a PNG beside it.
"""

from __future__ import annotations

import argparse
import json
import logging
import secrets
import tempfile
import time
from pathlib import Path

import numpy as np

from arcoord.cli import reporting
from arcoord.common.errors import ArcoordError

CHART = Path(__file__).resolve().parents[2] / "helm" / "arcoord"
NAMESPACE = "arcoord"
TIER_LABEL = "arcoord.io/tier"


def add_parser(sub) -> None:
    p = sub.add_parser("kubernetes", help="the kubernetes backend on a real control plane: register to pod bound")
    p.add_argument("--devices", type=int, default=50)
    p.add_argument("--engines", default="orbslam3+vio", help="engine preset of every device")
    p.add_argument("--kubelet-period-s", type=float, default=0.2, help="how often the kubelet's part looks")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None, help="PNG (default: beside the JSON)")
    p.set_defaults(func=run_kube_bench)


def _templates(plane, folder: Path) -> Path:
    """The pipeline ConfigMap's files as Helm renders the chart for ``plane``."""
    import helm_python as helm
    import yaml

    if not (CHART / "Chart.yaml").is_file():
        raise ArcoordError(f"the Helm chart is not at {CHART}: run from a clone of the repository")
    values = {"gateway": {"publicHost": "bench.example.com"},
              "tiers": {kind: {"nodeSelector": {TIER_LABEL: kind}} for kind in ("edge", "cloud")}}  # fmt: skip
    with helm.Config(kubeconfig_path=str(plane.kubeconfig()), namespace=NAMESPACE) as config, \
            helm.Chart.load(CHART) as chart:  # fmt: skip
        release = config.install(chart, "bench", values, namespace=NAMESPACE, dry_run="server")
    [pipeline] = [d for d in yaml.safe_load_all(release["manifest"]) if d and d["kind"] == "ConfigMap"
                  and d["metadata"]["name"].endswith("-pipeline")]  # fmt: skip
    for name, text in pipeline["data"].items():
        (folder / name).write_text(text)
    return folder


class _BindWatch:
    """When each pod of the namespace was first seen bound to a node (monotonic seconds), from a watch."""

    def __init__(self, core):
        import threading

        from kubernetes import watch

        self.bound: dict[str, float] = {}
        self._watch = watch.Watch()
        self._thread = threading.Thread(target=self._run, args=(core,), name="bind-watch", daemon=True)
        self._thread.start()

    def _run(self, core) -> None:
        import urllib3

        try:
            for event in self._watch.stream(core.list_namespaced_pod, NAMESPACE):
                pod = event["object"]
                if pod.spec.node_name and pod.metadata.name not in self.bound:
                    self.bound[pod.metadata.name] = time.monotonic()
        except urllib3.exceptions.HTTPError:
            pass  # the API server went away at the end of the run

    def stop(self) -> None:
        self._watch.stop()


def run_kube_bench(args: argparse.Namespace) -> int:
    from kubernetes import client, config

    from arcoord.common.calibration import DeviceCalibration
    from arcoord.orchestrator.backends import kubeobjects
    from arcoord.orchestrator.backends.base import DeviceSpec, VideoSpec
    from arcoord.orchestrator.backends.kubernetes import KubernetesBackend
    from arcoord.orchestrator.kubetesting import BUILD_SCRIPT, ControlPlane, Kubelet, NodeSpec, missing_binaries
    from arcoord.orchestrator.settings import OrchestratorSettings

    missing = missing_binaries()
    if missing:
        raise ArcoordError(f"the Kubernetes control plane is not built ({', '.join(missing)}): run `make kube` "
                           f"({BUILD_SCRIPT})")  # fmt: skip
    camera = {"width": 640, "height": 480, "fu": 458.0, "fv": 457.0, "cu": 320.0, "cv": 240.0}
    calibration = DeviceCalibration.from_dict({"camera": camera, "imu": {"rate_hz": 200.0}})
    room = str(max(8, args.devices * 4))  # CPU of each node: every device fits
    with tempfile.TemporaryDirectory(prefix="arcoord-kube-bench-") as tmp:
        folder = Path(tmp)
        started = time.monotonic()
        with ControlPlane(folder / "plane") as plane:
            plane_ready_s = time.monotonic() - started
            api = config.new_client_from_config(str(plane.kubeconfig()))
            core = client.CoreV1Api(api)
            core.create_namespace(client.V1Namespace(metadata=client.V1ObjectMeta(name=NAMESPACE)))
            kubelet = Kubelet(api, [NodeSpec("edge-0", {TIER_LABEL: "edge"}, cpu=room, memory="1Ti", pods="1000"),
                                    NodeSpec("cloud-0", {TIER_LABEL: "cloud"}, cpu=room, memory="1Ti", pods="1000")],
                              period_s=args.kubelet_period_s).start()  # fmt: skip
            (folder / "templates").mkdir()
            templates = _templates(plane, folder / "templates")
            token = folder / "token"
            token.write_text(plane.admin_token)
            settings = OrchestratorSettings(
                backend="kubernetes", token_secret=secrets.token_hex(32), admin_token=secrets.token_hex(32),
                start_timeout_s=60.0, kubernetes=dict(
                    api_url=plane.url, token_file=token, ca_file=plane.ca_file, namespace=NAMESPACE,
                    name_prefix="bench-arcoord", pod_template=templates / "device-pod.yaml",
                    tiers=templates / "tiers.yaml"),
            )  # fmt: skip
            logging.getLogger("arcoord.orchestrator.backends.kubernetes").setLevel(logging.WARNING)
            backend = KubernetesBackend(settings)
            binds = _BindWatch(core)
            register_s, bound_s = [], []
            try:
                for n in range(args.devices):
                    spec = DeviceSpec("bench", f"phone{n}", calibration, VideoSpec(640, 480, 30.0), args.engines)
                    t0 = time.monotonic()
                    backend.start_device(spec)
                    register_s.append(time.monotonic() - t0)
                    name = kubeobjects.object_name("bench-arcoord", "dev", "bench", spec.device)
                    if name in binds.bound:
                        bound_s.append(binds.bound[name] - t0)
                    print(f"\r  {n + 1}/{args.devices} devices: last {register_s[-1] * 1000:.0f} ms", end="",
                          flush=True)  # fmt: skip
                print()
                backend.close()
                t0 = time.monotonic()
                backend = KubernetesBackend(settings)
                rebuilt = backend.list()
                rebuild_s = time.monotonic() - t0
                t0 = time.monotonic()
                for handle in rebuilt:
                    backend.stop_device(handle.id)
                while core.list_namespaced_pod(NAMESPACE).items:
                    if time.monotonic() - t0 > 120:
                        raise ArcoordError("the devices' pods were not removed within 120 s")
                    time.sleep(0.1)
                removed_s = time.monotonic() - t0
            finally:
                binds.stop()
                backend.close()
                kubelet.stop()
                api.close()
    ms = np.array(register_s) * 1000
    bound_ms = np.array(bound_s) * 1000
    result = {
        "command": reporting.command_line("kubernetes", args),
        "machine": reporting.machine(),
        "control_plane": "etcd + kube-apiserver, kube-scheduler, kube-controller-manager 1.20.2 on loopback; the "
                         f"kubelet's part played every {args.kubelet_period_s} s (no container runtime)",
        "devices": args.devices,
        "engines": args.engines,
        "control_plane_ready_s": round(plane_ready_s, 2),
        "register_to_bound_ms": _quantiles(bound_ms),
        "bound_seen": len(bound_s),
        "register_to_ready_ms": _quantiles(ms),
        "rebuild_s": round(rebuild_s, 3),
        "rebuilt_devices": len(rebuilt),
        "delete_all_until_pods_gone_s": round(removed_s, 2),
    }  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    plot = args.plot or args.json.with_suffix(".png")
    _plot(ms, bound_ms, plot, result)
    b, r = result["register_to_bound_ms"], result["register_to_ready_ms"]
    print(f"register to pod bound: p50 {b['p50']:.0f} ms, p95 {b['p95']:.0f} ms, max {b['max']:.0f} ms; to ready: "
          f"p50 {r['p50']:.0f} ms, p95 {r['p95']:.0f} ms ({args.devices} devices, {args.engines}); rebuild of "
          f"{len(rebuilt)} devices {rebuild_s * 1000:.0f} ms; all deleted and their pods gone in {removed_s:.1f} s")
    print(f"wrote {args.json} and {plot}")
    return 0


def _quantiles(ms: np.ndarray) -> dict[str, float | None]:
    if not len(ms):
        return {"p50": None, "p95": None, "p99": None, "max": None}
    return {q: round(float(np.percentile(ms, p)), 1) for q, p in (("p50", 50), ("p95", 95), ("p99", 99))} | {
        "max": round(float(ms.max()), 1)
    }


def _plot(ms: np.ndarray, bound_ms: np.ndarray, path: Path, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(np.arange(1, len(ms) + 1), ms, marker=".", lw=0.8, label="to ready (the kubelet's part polls)")
    ax.plot(np.arange(1, len(bound_ms) + 1), bound_ms, marker=".", lw=0.8, label="to bound by the scheduler")
    ax.set_xlabel("device (registered one after another)")
    ax.set_ylabel("from registration (ms)")
    ax.legend()
    ax.set_title(f"kubernetes backend, {result['engines']}: p50 {result['register_to_ready_ms']['p50']:.0f} ms")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
