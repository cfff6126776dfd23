{{- /*
Neither the per-device pipeline nor the per-space global map is deployed by the chart: the orchestrator (kubernetes
backend) creates one pod per registered device and one per space from the templates in this ConfigMap, and deletes
them when the device or space goes. It reads
  device-pod.yaml  the pod: one container per service (decoder, each engine, selector). The orchestrator sets
                   metadata.name (<release>-arcoord-dev-<space>-<device>-<hash>, the name of the device's
                   ConfigMap, which owns the pod), the labels arcoord.io/space and arcoord.io/device, the values of the env entries left empty below (ARCOORD_SPACE,
                   ARCOORD_DEVICE and ARCOORD_CALIBRATION in every container, ARCOORD_WIDTH/HEIGHT in the
                   decoder: what device_plan gives each service), keeps only the engine containers the device's
                   engine preset names (e.g. orbslam3+vio: vio and orbslam3-mono-inertial; and sets the selector's
                   ARCOORD_ENGINES to them, in the preset's order of preference), and may replace the placement
                   with another tier's.
  globalmap-pod.yaml  a space's global map pod, created when the space is (ARCOORD_SPACE, its quotas of anchors
                   filled in; its volume "store" pointed at the space's claim).
  globalmap-pvc.yaml  the claim of a space's store (with globalmap.storage.persistent), named
                   <release>-arcoord-map-<space>-<hash>: it outlives the pod and goes when the space is deleted.
  tiers.yaml       nodeSelector and tolerations of the edge and cloud tiers.
One pod per device, not one per service: its services exchange every frame, so they share a node, a network
namespace (bus hops over loopback) and /dev/shm (Zenoh shared memory for the frames); each keeps its own
container, image and restart (an engine's restart is a fresh engine process, in a new map epoch).
*/ -}}
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "arcoord.component" (dict "root" . "component" "pipeline") }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "pipeline") | nindent 4 }}
data:
  device-pod.yaml: |
    {{- include "arcoord.pipelinePod" . | nindent 4 }}
  globalmap-pod.yaml: |
    {{- include "arcoord.globalmapPod" . | nindent 4 }}
  {{- if .Values.globalmap.storage.persistent }}
  globalmap-pvc.yaml: |
    {{- include "arcoord.globalmapClaim" . | nindent 4 }}
  {{- end }}
  tiers.yaml: |
    {{- toYaml .Values.tiers | nindent 4 }}
