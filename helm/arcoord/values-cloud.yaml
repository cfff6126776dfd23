# arcoord on a cloud cluster with an edge node pool: cloud nodes in a region, and edge nodes close to the devices
# (a provider's local or wavelength zones, or on-site nodes joined to the cluster). The edge pool takes only the
# real-time path (gateway, Zenoh router, device pipelines, global maps), the cloud pool the orchestrator; more
# gateways, more devices, larger requests. Over the chart's values.yaml:
#
#   helm install ar helm/arcoord -f helm/arcoord/values-cloud.yaml --set gateway.publicHost=ar.example.com
#
# The node pools' labels and the edge pool's taint, which keeps other workloads off it:
#   kubectl label node <edge node> arcoord.io/tier=edge && kubectl taint node <edge node> arcoord.io/tier=edge:NoSchedule
#   kubectl label node <cloud node> arcoord.io/tier=cloud

tiers:
  edge:
    nodeSelector:
      arcoord.io/tier: edge
    tolerations:
      - {key: arcoord.io/tier, operator: Equal, value: edge, effect: NoSchedule}
  cloud:
    nodeSelector:
      arcoord.io/tier: cloud
    tolerations: []

zenoh:
  resources:
    requests: {cpu: 250m, memory: 128Mi}
    limits: {cpu: "2", memory: 512Mi}

gateway:
  # Two gateways behind the LoadBalancer; the Service's client-IP affinity keeps each device on one of them.
  replicas: 2
  service:
    type: LoadBalancer
    # The provider's load balancer for UDP, e.g. on AWS:
    # service.beta.kubernetes.io/aws-load-balancer-type: nlb
    annotations: {}
  resources:
    requests: {cpu: "1", memory: 512Mi}
    limits: {cpu: "4", memory: 2Gi}

# One gateway at a time may go in a drain; the router and the orchestrator (one pod each) may move.
podDisruptionBudget:
  gateway:
    minAvailable: 1

orchestrator:
  maxDevices: 64
  resources:
    requests: {cpu: 250m, memory: 256Mi}
    limits: {cpu: "2", memory: 1Gi}

globalmap:
  storage:
    size: 10Gi
  resources:
    requests: {cpu: 500m, memory: 1Gi}
    limits: {cpu: "2", memory: 4Gi}

# With the Prometheus Operator installed: serviceMonitor.enabled=true (and its labels your Prometheus selects by).
# The orchestrator's API for devices and admins outside the cluster: ingress.enabled=true, ingress.host=...
