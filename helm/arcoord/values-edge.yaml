# arcoord on an edge cluster: a few small nodes at the venue, next to the devices (k3s or a similar distribution),
# and nothing farther away. Everything runs here, so the profile is about fitting: smaller requests and limits, one
# gateway, fewer devices at once. Over the chart's values.yaml:
#
#   helm install ar helm/arcoord -f helm/arcoord/values-edge.yaml --set gateway.publicHost=ar.venue.example
#
# Label the nodes that may carry the real-time path (every video frame crosses the gateway, the Zenoh router and
# the device's pipeline pod):  kubectl label node <node> arcoord.io/tier=edge

tiers:
  edge:
    nodeSelector:
      arcoord.io/tier: edge
  # No cloud nodes here: the orchestrator (off the real-time path) runs on any node, a control-plane one too.
  cloud:
    nodeSelector: {}

zenoh:
  resources:
    requests: {cpu: 50m, memory: 32Mi}
    limits: {cpu: 500m, memory: 128Mi}

gateway:
  # One gateway: with more, the Service's client-IP affinity has to hold a device's UDP and WebSocket together.
  replicas: 1
  resources:
    requests: {cpu: 250m, memory: 128Mi}
    limits: {cpu: "1", memory: 512Mi}

orchestrator:
  # Every device runs a pipeline pod (decoder, its engines, selector: 1.35 CPUs requested with the default engine,
  # 1.85 with orbslam3+vio): admit only what the edge nodes can hold.
  maxDevices: 4
  resources:
    requests: {cpu: 50m, memory: 96Mi}
    limits: {cpu: 500m, memory: 256Mi}

globalmap:
  storage:
    size: 1Gi
  resources:
    requests: {cpu: 100m, memory: 192Mi}
    limits: {cpu: "1", memory: 768Mi}
