{{- /*
The per-device pipeline is not deployed by the chart: the orchestrator (kubernetes backend) creates one pod per
registered device from the template in this ConfigMap, and deletes it when the device goes. It reads
  device-pod.yaml  the pod: one container per service (decoder, each engine, selector). The orchestrator sets
                   metadata.name (e.g. <release>-arcoord-dev-<space>-<device>), the labels arcoord.io/space and
                   arcoord.io/device, the values of the env entries left empty below (ARCOORD_SPACE,
                   ARCOORD_DEVICE and ARCOORD_CALIBRATION in every container, ARCOORD_WIDTH/HEIGHT in the
                   decoder: what device_plan gives each service), keeps only the engine containers the device's
                   engine preset names (e.g. orbslam3+vio: vio and orbslam3-mono-inertial; and sets the selector's
                   ARCOORD_ENGINES to them, in the preset's order of preference), and may replace the placement
                   with another tier's.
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
  tiers.yaml: |
    {{- toYaml .Values.tiers | nindent 4 }}
