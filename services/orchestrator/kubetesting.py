"""A real Kubernetes control plane on loopback for the tests and benchmarks of the kubernetes backend: etcd,
kube-apiserver, kube-scheduler and kube-controller-manager (1.20.2, built from Debian's source by
``tests/k8s/build-control-plane.sh``, which ``make kube`` runs; Debian's etcd).

No kubelet can run here (no container runtime), so ``Kubelet`` plays its part for the Node objects it
registers by API: it keeps their leases and Ready condition fresh, marks bound pods Running with every
container ready, and deletes pods the garbage collector or a user marked for deletion with grace 0. Tests say
so where it matters.
"""

from __future__ import annotations

import os
import secrets
import shutil
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_BIN = Path(os.environ.get("ARCOORD_KUBE_BIN", Path.home() / ".cache/arcoord/kube-1.20.2"))
START_TIMEOUT_S = 60.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The script that builds the binaries (`make kube`), in the repository beside the tests that use them.
BUILD_SCRIPT = "tests/k8s/build-control-plane.sh"


def missing_binaries(bin_dir: Path = DEFAULT_BIN) -> list[str]:
    """What of the control plane is not installed (``make kube`` builds it; ``make test`` runs that)."""
    missing = [] if shutil.which("etcd") else ["etcd (Debian's etcd-server)"]
    return missing + [str(bin_dir / b) for b in ("kube-apiserver", "kube-scheduler", "kube-controller-manager")
                      if not (bin_dir / b).is_file()]  # fmt: skip


def _service_account_key(path: Path) -> None:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import rsa

    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.TraditionalOpenSSL,
                                       serialization.NoEncryption()))  # fmt: skip
    path.with_suffix(".pub").write_bytes(key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))  # fmt: skip


@dataclass
class ControlPlane:
    """etcd + kube-apiserver + kube-scheduler + kube-controller-manager under ``folder``; a context manager."""

    folder: Path
    bin_dir: Path = DEFAULT_BIN
    admin_token: str = field(default_factory=lambda: secrets.token_hex(16))
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)

    def __post_init__(self):
        self.folder = Path(self.folder)
        self.port = free_port()
        self.etcd_port, self.etcd_peer_port = free_port(), free_port()
        self.tokens: dict[str, tuple[str, str]] = {"admin": (self.admin_token, "system:masters")}

    @property
    def url(self) -> str:
        return f"https://127.0.0.1:{self.port}"

    @property
    def ca_file(self) -> Path:
        return self.folder / "certs" / "apiserver.crt"  # the API server's self-signed serving certificate

    def add_token(self, user: str, group: str = "") -> str:
        """A static bearer token for ``user`` (read by the API server at start: call before ``start``)."""
        token = secrets.token_hex(16)
        self.tokens[user] = (token, group)
        return token

    def kubeconfig(self, user: str = "admin") -> Path:
        path = self.folder / f"{user}.kubeconfig"
        token = self.tokens[user][0]
        path.write_text(f"""apiVersion: v1
kind: Config
clusters:
- name: local
  cluster: {{server: "{self.url}", certificate-authority: "{self.ca_file}"}}
users:
- name: {user}
  user: {{token: "{token}"}}
contexts:
- name: local
  context: {{cluster: local, user: {user}}}
current-context: local
""")
        return path

    def _spawn(self, name: str, argv: list[str]) -> None:
        log = open(self.folder / f"{name}.log", "wb")
        self.processes[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def start(self) -> ControlPlane:
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "certs").mkdir(exist_ok=True)
        _service_account_key(self.folder / "sa.key")
        with open(self.folder / "tokens.csv", "w") as f:
            for user, (token, group) in self.tokens.items():
                f.write(f'{token},{user},{user},"{group}"\n' if group else f"{token},{user},{user}\n")
        self._spawn("etcd", [
            "etcd", "--data-dir", str(self.folder / "etcd"), "--name", "arcoord-test",
            "--listen-client-urls", f"http://127.0.0.1:{self.etcd_port}",
            "--advertise-client-urls", f"http://127.0.0.1:{self.etcd_port}",
            "--listen-peer-urls", f"http://127.0.0.1:{self.etcd_peer_port}",
            "--initial-advertise-peer-urls", f"http://127.0.0.1:{self.etcd_peer_port}",
            "--initial-cluster", f"arcoord-test=http://127.0.0.1:{self.etcd_peer_port}",
        ])  # fmt: skip
        self._spawn("kube-apiserver", [
            str(self.bin_dir / "kube-apiserver"), "--etcd-servers", f"http://127.0.0.1:{self.etcd_port}",
            "--bind-address", "127.0.0.1", "--advertise-address", "127.0.0.1", "--secure-port", str(self.port),
            "--insecure-port", "0", "--cert-dir", str(self.folder / "certs"),
            "--token-auth-file", str(self.folder / "tokens.csv"), "--authorization-mode", "Node,RBAC",
            "--service-account-key-file", str(self.folder / "sa.pub"),
            "--service-account-signing-key-file", str(self.folder / "sa.key"),
            "--service-account-issuer", "https://kubernetes.default.svc",
            "--service-cluster-ip-range", "10.96.0.0/16",
        ])  # fmt: skip
        self.wait_ready()
        config = str(self.kubeconfig())
        self._spawn("kube-scheduler", [
            str(self.bin_dir / "kube-scheduler"), "--kubeconfig", config, "--leader-elect=false", "--port", "0",
            "--secure-port", "0",
        ])  # fmt: skip
        self._spawn("kube-controller-manager", [
            str(self.bin_dir / "kube-controller-manager"), "--kubeconfig", config, "--leader-elect=false",
            "--port", "0", "--secure-port", "0", "--service-account-private-key-file", str(self.folder / "sa.key"),
            "--use-service-account-credentials=false", "--controllers", "*", "--root-ca-file", str(self.ca_file),
        ])  # fmt: skip
        return self

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        import ssl
        import urllib.request

        deadline = time.monotonic() + timeout_s
        context = ssl.create_default_context()
        context.check_hostname, context.verify_mode = False, ssl.CERT_NONE
        request = urllib.request.Request(f"{self.url}/readyz", headers={"Authorization": f"Bearer {self.admin_token}"})
        while True:
            for name, p in self.processes.items():
                if p.poll() is not None:
                    tail = (self.folder / f"{name}.log").read_text(errors="replace")[-3000:]
                    raise RuntimeError(f"{name} exited with code {p.returncode}:\n{tail}")
            try:
                with urllib.request.urlopen(request, context=context, timeout=2) as reply:
                    if reply.status == 200:
                        return
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the API server did not get ready within {timeout_s:.0f} s")
            time.sleep(0.2)

    def close(self) -> None:
        for name in ("kube-controller-manager", "kube-scheduler", "kube-apiserver", "etcd"):
            p = self.processes.pop(name, None)
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    def __enter__(self) -> ControlPlane:
        try:
            return self.start()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class NodeSpec:
    name: str
    labels: dict[str, str]
    cpu: str = "8"
    memory: str = "16Gi"
    pods: str = "110"


class Kubelet:
    """The kubelet's part, played by API for ``nodes`` (no container runtime runs here): registers them, keeps
    their leases and Ready condition fresh, reports bound pods Running and ready, and deletes pods marked for
    deletion with grace 0 (a real kubelet would stop their containers first)."""

    def __init__(self, api_client, nodes: list[NodeSpec], period_s: float = 1.0):
        from kubernetes import client

        self.core = client.CoreV1Api(api_client)
        self.coordination = client.CoordinationV1Api(api_client)
        self.nodes = {n.name: n for n in nodes}
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="kubelet-stand-in", daemon=True)
        self.errors: list[str] = []
        self._ips: dict[str, str] = {}  # pod uid -> the IP it was given

    def start(self) -> Kubelet:
        for node in self.nodes.values():
            self._register(node)
        self._thread.start()
        for name in self.nodes:
            self.wait_schedulable(name)
        return self

    def add(self, node: NodeSpec) -> None:
        """A node joins the cluster (registered, then kept Ready with the others); returns once it takes pods."""
        self._register(node)
        self.nodes = {**self.nodes, node.name: node}
        self.wait_schedulable(node.name)

    def wait_schedulable(self, name: str, timeout_s: float = 30.0) -> None:
        """Until the node controller has lifted the not-ready taint it puts on a new node (about 1.5 s here): the
        node then takes pods, as an administrator would see it before using the cluster."""
        deadline = time.monotonic() + timeout_s
        while True:
            taints = self.core.read_node(name).spec.taints or []
            if not any(t.key.startswith("node.kubernetes.io/") for t in taints):
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"node {name} still tainted after {timeout_s:.0f} s: {[t.key for t in taints]}")
            time.sleep(0.1)

    def remove(self, name: str) -> None:
        """A node leaves the cluster (no longer kept Ready; its Node object deleted)."""
        self.nodes = {k: v for k, v in self.nodes.items() if k != name}
        self.core.delete_node(name)

    def _register(self, node: NodeSpec) -> None:
        from kubernetes import client

        capacity = {"cpu": node.cpu, "memory": node.memory, "pods": node.pods}
        body = client.V1Node(
            metadata=client.V1ObjectMeta(name=node.name, labels={"kubernetes.io/hostname": node.name, **node.labels}),
            status=client.V1NodeStatus(capacity=capacity, allocatable=capacity),
        )
        self.core.create_node(body)
        self._heartbeat(node.name)

    def _heartbeat(self, name: str) -> None:
        import datetime

        from kubernetes import client

        now = datetime.datetime.now(datetime.timezone.utc)
        ready = {"type": "Ready", "status": "True", "reason": "KubeletReady", "message": "kubelet stand-in",
                 "lastHeartbeatTime": now.isoformat(), "lastTransitionTime": now.isoformat()}  # fmt: skip
        self.core.patch_node_status(name, {"status": {"conditions": [ready]}})
        lease = client.V1Lease(
            metadata=client.V1ObjectMeta(name=name, namespace="kube-node-lease"),
            spec=client.V1LeaseSpec(holder_identity=name, lease_duration_seconds=40, renew_time=now),
        )
        try:
            self.coordination.patch_namespaced_lease(name, "kube-node-lease", {"spec": {
                "holderIdentity": name, "leaseDurationSeconds": 40, "renewTime": now.isoformat()}})
        except client.ApiException as exc:
            if exc.status != 404:
                raise
            self.coordination.create_namespaced_lease("kube-node-lease", lease)

    def _pods(self) -> None:
        import datetime

        now = datetime.datetime.now(datetime.timezone.utc).isoformat()
        for pod in self.core.list_pod_for_all_namespaces().items:
            if pod.spec.node_name not in self.nodes:
                continue
            ns, name = pod.metadata.namespace, pod.metadata.name
            if pod.metadata.deletion_timestamp is not None:
                self.core.delete_namespaced_pod(name, ns, grace_period_seconds=0)
            elif (pod.status.phase or "Pending") == "Pending":
                containers = [{"name": c.name, "ready": True, "restartCount": 0, "image": c.image, "imageID": "",
                               "started": True, "state": {"running": {"startedAt": now}}}
                              for c in pod.spec.containers]  # fmt: skip
                conditions = [{"type": t, "status": "True", "lastTransitionTime": now}
                              for t in ("Initialized", "Ready", "ContainersReady", "PodScheduled")]  # fmt: skip
                n = len(self._ips)
                ip = self._ips.setdefault(pod.metadata.uid, f"10.244.{n // 250}.{n % 250 + 2}")
                self.core.patch_namespaced_pod_status(name, ns, {"status": {
                    "phase": "Running", "startTime": now, "podIP": ip, "hostIP": "127.0.0.1",
                    "conditions": conditions, "containerStatuses": containers}})  # fmt: skip

    def fail(self, name: str, namespace: str, reason: str = "Evicted") -> None:
        """Report the pod failed, as a kubelet does when it evicts it (its node out of memory, say)."""
        self.core.patch_namespaced_pod_status(name, namespace, {"status": {
            "phase": "Failed", "reason": reason, "message": f"kubelet stand-in: {reason.lower()}",
            "conditions": [{"type": "Ready", "status": "False", "reason": reason}]}})  # fmt: skip

    def _run(self) -> None:
        last_beat = 0.0
        while not self._stop.wait(self.period_s / 4):
            try:
                if time.monotonic() - last_beat >= self.period_s:
                    last_beat = time.monotonic()
                    for name in self.nodes:
                        self._heartbeat(name)
                self._pods()
            except Exception as exc:  # the API server going away at the end of a test, say
                self.errors.append((repr(exc) + " " + str(getattr(exc, "body", "")))[:600])

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def wait_service_account(core, name: str, namespace: str, timeout_s: float = 30.0, token: bool = False):
    """The service account once the controller manager made it (and, with ``token``, its token Secret)."""
    from kubernetes import client

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            account = core.read_namespaced_service_account(name, namespace)
            if not token or account.secrets:
                return account
        except client.ApiException as exc:
            if exc.status != 404:
                raise
        if time.monotonic() > deadline:
            raise TimeoutError(f"no service account {namespace}/{name}{' token' if token else ''} in {timeout_s} s")
        time.sleep(0.2)


def container_env(container: dict, secret_value, namespace: str) -> dict[str, str]:
    """A container's env as its kubelet resolves it: ``valueFrom`` secret keys by ``secret_value(name, key)``, the
    pod's namespace; any other source is refused (the tests would not know it)."""
    env = {}
    for entry in container.get("env") or []:
        source = entry.get("valueFrom")
        if source is None:
            env[entry["name"]] = entry.get("value", "")
        elif "secretKeyRef" in source:
            env[entry["name"]] = secret_value(source["secretKeyRef"]["name"], source["secretKeyRef"]["key"])
        elif source.get("fieldRef", {}).get("fieldPath") == "metadata.namespace":
            env[entry["name"]] = namespace
        else:
            raise ValueError(f"cannot resolve {entry}")
    return env
