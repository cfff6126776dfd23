# arcoord Helm chart values. Static here: the Zenoh router, the gateway and the orchestrator. A device's pipeline
# (decoder + engines + selector, one pod per device) is created by the orchestrator when the device registers,
# from the pod template this chart renders into the ConfigMap <release>-arcoord-pipeline (see `pipeline`).
#
#   helm install ar helm/arcoord --set gateway.publicHost=ar.example.com

global:
  # Prefix of every arcoord image ("" = the repositories as written, e.g. arcoord/gateway on Docker Hub).
  imageRegistry: ""
  # Tag of every arcoord image that sets none; "" = the chart's appVersion.
  imageTag: ""
  imagePullPolicy: IfNotPresent
  imagePullSecrets: []
  logLevel: INFO

# Placement tiers. Edge nodes are close to the devices (the gateway, the Zenoh router, device pipelines:
# every frame crosses them); cloud nodes hold what is not on the real-time path (the orchestrator). Label your
# nodes and fill in the selectors, e.g. `kubectl label node n1 arcoord.io/tier=edge`. Empty selectors place
# pods anywhere (a one-node cluster). The orchestrator reads both tiers to place each device's pipeline.
tiers:
  edge:
    nodeSelector: {}
    #  arcoord.io/tier: edge
    tolerations: []
  cloud:
    nodeSelector: {}
    #  arcoord.io/tier: cloud
    tolerations: []

# Device tokens are signed with the token secret (gateway and orchestrator share it); the admin token guards
# the orchestrator's admin API; the store key encrypts the global maps' SQLite files at rest. Give an existing
# Secret (keys token-secret, admin-token, store-key), or values, or leave them empty: the chart then generates
# random ones once and keeps them across upgrades (a lost store key makes the saved maps unreadable).
secrets:
  existingSecret: ""
  tokenSecret: ""
  adminToken: ""
  storeKey: ""

# Security context of every arcoord container (the images run as uid 10001).
podSecurityContext:
  runAsNonRoot: true
  runAsUser: 10001
  runAsGroup: 10001
  fsGroup: 10001
  seccompProfile:
    type: RuntimeDefault
containerSecurityContext:
  allowPrivilegeEscalation: false
  readOnlyRootFilesystem: true
  capabilities:
    drop: [ALL]

zenoh:
  image:
    repository: eclipse/zenoh
    tag: "1.10.2"  # the router of the eclipse-zenoh Python binding arcoord pins
  tier: edge
  port: 7447
  # The routers of the other clusters this release's devices and spaces span (placement across clusters:
  # ARCOORD_KUBERNETES__CLUSTERS), e.g. ["tcp/zenoh.cloud.example.com:7447"]: this router links to each, so a
  # device's keyframes reach its space's global map wherever each runs. Those routers must be reachable
  # (zenoh.service.type LoadBalancer on their side, and the NetworkPolicy's networkPolicy.extraEgress here).
  connect: []
  service:
    type: ClusterIP
    annotations: {}
  resources:
    requests: {cpu: 100m, memory: 64Mi}
    limits: {cpu: "1", memory: 256Mi}

# The authenticated bus (arcoord.common.busacl): mutual TLS on every Zenoh link and on gRPC control, and access rules
# so that each service may put, subscribe and query only its own keys. The shared router knows roles (the gateway,
# the orchestrator, the tenants' routers); each device's pod and each space's global map pod holds a router of its
# own, ruled for that one tenant and linked up to the shared router, whose certificates the orchestrator issues from
# the bus's CA when it creates the pod (a Secret owned with the pod). Every container mounts the CA's certificate
# and its own certificate and key only; the orchestrator alone holds the CA's key.
bus:
  tls:
    enabled: true
    # A Secret of the bus's CA and the static roles' certificates (keys ca.pem, ca.key, router.pem, router.key,
    # gateway.pem, gateway.key, orchestrator.pem, orchestrator.key; the router's names must cover its Service
    # <release>-arcoord-zenoh), e.g. to share one CA between the clusters whose routers link (zenoh.connect).
    # Empty: the chart generates a CA and those certificates once and keeps them across upgrades (delete the
    # Secret <release>-arcoord-bus and upgrade to issue new ones).
    existingSecret: ""
  # The router in each tenant's pod: what it requests; it listens on the pod's loopback only.
  router:
    port: 7447
    resources:
      requests: {cpu: 50m, memory: 64Mi}
      limits: {cpu: 500m, memory: 256Mi}

# TLS at the edges: the name of a kubernetes.io/tls Secret (keys tls.crt, tls.key) in the release's namespace whose
# certificate covers gateway.publicHost and the orchestrator's address. Set: the gateway's WebSocket serves wss://
# and the orchestrator's API https:// with it, and devices are told wss:// URLs. Empty: both plain (gateway.wsScheme
# then says what devices are told, e.g. wss behind a TLS-terminating proxy).
tls:
  secretName: ""

# The orchestrator's device API (registration, admin, /docs) through an Ingress, for devices and admins outside
# the cluster (templates/ingress.yaml). host "" answers every host name. TLS at the Ingress: ingress.tls (the
# Ingress's own list of {secretName, hosts}) when given, else tls.secretName for host. With tls.secretName the
# orchestrator itself serves HTTPS: tell the controller, e.g. nginx.ingress.kubernetes.io/backend-protocol: HTTPS.
ingress:
  enabled: false
  className: ""
  host: ""
  path: /
  pathType: Prefix
  annotations: {}
  tls: []

# NetworkPolicies (templates/networkpolicy.yaml): every pod of the release (the orchestrator's pipeline and global
# map pods too) refuses what it does not need. Ingress: the gateway's UDP and WebSocket ports and the orchestrator's
# API from anywhere; the Zenoh router from the release's pods; the pipeline pods' and global maps' gRPC from the
# orchestrator; metrics ports from metricsFrom. Egress: DNS, the Zenoh router, and for the orchestrator its gRPC to
# pipeline pods and global maps and the Kubernetes API. Enforced only by a network plugin that implements
# NetworkPolicy (Calico, Cilium, kube-router as in k3s, ...).
networkPolicy:
  enabled: true
  # Who may scrape the metrics ports (Prometheus): NetworkPolicyPeers, by default every pod of the namespace named
  # monitoring (Kubernetes labels each namespace with its name). A list, so that yours replaces it whole, e.g.
  # [{namespaceSelector: {matchLabels: {team: obs}}, podSelector: {matchLabels: {app.kubernetes.io/name: prometheus}}}];
  # [{namespaceSelector: {}}] is every namespace, [] no one.
  metricsFrom:
    - namespaceSelector:
        matchLabels:
          kubernetes.io/metadata.name: monitoring
  # false leaves egress open (only ingress is restricted).
  restrictEgress: true
  # Where names are resolved: port 53 (UDP and TCP) of these NetworkPolicyPeers; [] = any address (the cluster
  # DNS, or NodeLocal DNSCache's link-local one), e.g. [{namespaceSelector: {}, podSelector: {matchLabels: {k8s-app: kube-dns}}}].
  dnsPeers: []
  # The Kubernetes API the orchestrator creates pipeline pods with: 443 is the kubernetes Service's port, 6443 the
  # API server's own (what most CNIs see once the Service address is translated). Narrow cidrs to the control
  # plane's addresses where they are known.
  kubernetesApi:
    cidrs: [0.0.0.0/0]
    ports: [443, 6443]
  # More egress rules (NetworkPolicyEgressRule) for every pod of the release, e.g. to an OpenTelemetry collector.
  extraEgress: []
  # The routers of other clusters that link to this one (their zenoh.connect): NetworkPolicyPeers, e.g.
  # [{ipBlock: {cidr: 203.0.113.0/24}}]; [] = only the release's pods reach the router.
  zenohPeers: []

# PodDisruptionBudgets (templates/pdb.yaml): how many pods of each component a voluntary disruption (a node
# drain, a cluster upgrade) may take at once. Each takes maxUnavailable, or minAvailable when that is set (a
# number or a percentage such as "50%"). The router and the orchestrator run one pod each: maxUnavailable 1 lets a
# drain move them (a short outage, devices reconnect); minAvailable 1 makes every drain wait for you instead.
podDisruptionBudget:
  enabled: true
  gateway:
    maxUnavailable: 1
  zenoh:
    maxUnavailable: 1
  orchestrator:
    maxUnavailable: 1

# A Prometheus Operator ServiceMonitor (monitoring.coreos.com/v1, its CRD must exist) for the gateway's and the
# orchestrator's metrics, through the Services <release>-arcoord-<component>-metrics rendered with it. Off,
# Prometheus finds every pod by its prometheus.io/* annotations (deploy/prometheus/kubernetes.yml).
serviceMonitor:
  enabled: false
  # The namespace of the ServiceMonitor ("" = the release's); it scrapes the release's namespace either way.
  namespace: ""
  # Labels your Prometheus selects ServiceMonitors by, e.g. release: kube-prometheus-stack.
  labels: {}
  interval: 30s
  scrapeTimeout: 10s

gateway:
  image:
    repository: arcoord/gateway
    tag: ""
  tier: edge
  # More than one replica relies on the Service's client-IP affinity to keep a device's UDP and WebSocket on
  # one gateway.
  replicas: 1
  # The address devices reach the gateway at (the LoadBalancer's DNS name or IP): required. The orchestrator
  # hands it out at registration (udp host, ws_url).
  publicHost: ""
  udpPort: 7600
  httpPort: 7601
  metricsPort: 9100
  # The oldest device protocol version accepted: 3 refuses versions 1 and 2, whose datagrams a restarted gateway
  # cannot tell from replays (PROTOCOL.md); 1 admits devices of SDKs that predate version 3.
  minProtocol: 3
  # Scheme of the WebSocket URL handed out without tls.secretName: "ws", or "wss" behind a TLS-terminating proxy.
  wsScheme: ws
  service:
    type: LoadBalancer
    # Local keeps the devices' source addresses (the gateway answers UDP to them) and saves a hop.
    externalTrafficPolicy: Local
    annotations: {}
  resources:
    requests: {cpu: 500m, memory: 256Mi}
    limits: {cpu: "2", memory: 1Gi}

orchestrator:
  image:
    repository: arcoord/orchestrator
    tag: ""
  tier: cloud
  apiPort: 7700
  # Prometheus /metrics in plain HTTP (also on the API, which serves TLS with tls.secretName)
  metricsPort: 9104
  # Where device pipelines run: kubernetes (pods in this namespace, from the pipeline template).
  backend: kubernetes
  maxDevices: 16
  # Placement across clusters: the name of a Secret holding clusters.yaml (a list: name, kind edge or cloud,
  # rtt_ms, capacity {cpu_m, memory_mib, max_devices}, api_url, token_file, ca_file, namespace; see
  # arcoord.orchestrator.placement) and the token and CA files it names, under /etc/arcoord/clusters/. Empty: this
  # cluster alone, through the orchestrator's ServiceAccount, as pipeline.tier.
  clustersSecret: ""
  # Placement counts what other workloads' pods request on the nodes, as the scheduler does: the ClusterRole then
  # lets the orchestrator list the pods of every namespace (their specs included). false: it lists nodes only, and
  # placement counts their allocatable as if nothing else ran there (the scheduler still has the last word).
  countOtherWorkloads: true
  service:
    type: ClusterIP
    annotations: {}
  resources:
    requests: {cpu: 100m, memory: 128Mi}
    limits: {cpu: "1", memory: 512Mi}

# The global map: one pod per space, which the orchestrator starts when the space is created (by its first device's
# registration, or POST /v1/spaces) and deletes with it, from the template this chart renders into the ConfigMap
# <release>-arcoord-pipeline. It places every device of its space in one frame and keeps the space's anchors (the
# space's quotas: at most 10000 live), its state in an SQLite file on a PersistentVolumeClaim of storage.size per
# space (kept when the pod goes, deleted with the space), encrypted with the store key. On the edge tier: the
# devices of a space are near it, and so are their keyframes.
globalmap:
  image:
    repository: arcoord/globalmap
    tag: ""
  tier: edge
  maxKeyframesPerMap: 2000
  storage:
    # false: an emptyDir (a space's map is lost with its pod), for clusters without a storage provisioner
    persistent: true
    size: 2Gi
    storageClassName: ""
  grpcPort: 7803
  metricsPort: 9103
  resources:
    requests: {cpu: 100m, memory: 256Mi}
    limits: {cpu: "1", memory: 1Gi}

# The per-device pipeline pod template (not deployed by the chart: the orchestrator creates one pod per device).
pipeline:
  tier: edge
  # Shared memory of the pod (/dev/shm, a memory-backed emptyDir), for frames between its containers.
  shmSizeLimit: 256Mi
  decoder:
    image:
      repository: arcoord/decoder
      tag: ""
    grpcPort: 7801
    metricsPort: 9101
    resources:
      requests: {cpu: 250m, memory: 128Mi}
      limits: {cpu: "1", memory: 512Mi}
  selector:
    image:
      repository: arcoord/selector
      tag: ""
    # The learned selector for every device: shipped (the selector image's model over the device's engines, where
    # one ships; forwarding otherwise) or a model file or directory in the image; empty forwards (vio first).
    model: shipped
    grpcPort: 7802
    metricsPort: 9102
    resources:
      requests: {cpu: 100m, memory: 128Mi}
      limits: {cpu: 500m, memory: 512Mi}
  # One container per engine; the orchestrator keeps those the device's engine preset names (e.g. orbslam3+vio:
  # vio and orbslam3-mono-inertial). Ports: 7810+i / 9110+i, one pair per engine (the pod shares one network
  # namespace). licence: the image's (its org.opencontainers.image.licenses), listed by the install notes. The
  # ORB-SLAM3 image is GPL-3.0 (it contains ORB-SLAM3); the vio and direct images, like every other arcoord image,
  # Apache-2.0. Every engine listed is available; a device runs only those its registration names (one naming none
  # gets the orchestrator's default engines, ARCOORD_DEFAULT_ENGINES: orbslam3-mono-inertial).
  engines:
    - name: orbslam3-mono-inertial
      image:
        repository: arcoord/engine-orbslam3
        tag: ""
      licence: GPL-3.0-only
      grpcPort: 7810
      metricsPort: 9110
      resources:
        requests: {cpu: "1", memory: 1Gi}
        limits: {cpu: "2", memory: 2Gi}
    - name: orbslam3-mono
      image:
        repository: arcoord/engine-orbslam3
        tag: ""
      licence: GPL-3.0-only
      grpcPort: 7811
      metricsPort: 9111
      resources:
        requests: {cpu: "1", memory: 1Gi}
        limits: {cpu: "2", memory: 2Gi}
    # Ours, on gtsam (KLT + IMU preintegration + iSAM2 fixed-lag smoother): metric, no vocabulary.
    - name: vio
      image:
        repository: arcoord/engine-vio
        tag: ""
      licence: Apache-2.0
      grpcPort: 7812
      metricsPort: 9112
      resources:
        requests: {cpu: 500m, memory: 512Mi}
        limits: {cpu: "1", memory: 1Gi}
    # Ours, experimental: photometric odometry on inverse-depth keyframes (numpy, OpenCV), metric by the IMU
    # (gtsam preintegration); no vocabulary. Available, but in no default and no named preset: a device runs it
    # only when its registration asks for it (engines "direct", or a list such as "vio,direct").
    - name: direct
      image:
        repository: arcoord/engine-direct
        tag: ""
      licence: Apache-2.0
      grpcPort: 7813
      metricsPort: 9113
      resources:
        requests: {cpu: 500m, memory: 512Mi}
        limits: {cpu: "1", memory: 1Gi}
