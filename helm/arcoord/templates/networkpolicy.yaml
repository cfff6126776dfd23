{{- /* NetworkPolicies (networkPolicy): the release's pods deny all ingress (and egress, networkPolicy.restrictEgress)
but what each component needs. Policies add up: a pod admits what any policy selecting it allows. Ingress ports are
the containers' port names (a rename in a template follows), egress ports numbers (a port name in an egress rule is
resolved on the destination, which not every CNI does). Traffic from a pod's own node (the kubelet's probes) is
always allowed. */ -}}
{{- if .Values.networkPolicy.enabled }}
{{- $np := .Values.networkPolicy }}
{{- $p := .Values.pipeline }}
---
# Nothing in or out that a policy below does not allow.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "arcoord.component" (dict "root" . "component" "default-deny") }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "network") | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "arcoord.releaseSelectorLabels" . | nindent 6 }}
  policyTypes:
    - Ingress
    {{- if $np.restrictEgress }}
    - Egress
    {{- end }}
{{- if $np.restrictEgress }}
---
# What every pod of the release reaches: DNS and the Zenoh router (every arcoord service is its client).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "arcoord.component" (dict "root" . "component" "egress") }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "network") | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "arcoord.releaseSelectorLabels" . | nindent 6 }}
  policyTypes:
    - Egress
  egress:
    - ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
      {{- with $np.dnsPeers }}
      to:
        {{- toYaml . | nindent 8 }}
      {{- end }}
    - to:
        - podSelector:
            matchLabels:
              {{- include "arcoord.selectorLabels" (dict "root" . "component" "zenoh") | nindent 14 }}
      ports:
        - {protocol: TCP, port: {{ .Values.zenoh.port }}}
    {{- with $np.extraEgress }}
    {{- toYaml . | nindent 4 }}
    {{- end }}
{{- end }}
---
# The Zenoh router: clients are the release's pods (gateway, orchestrator, global maps, pipeline pods); the routers
# of other clusters (networkPolicy.zenohPeers) link to it, and it links to theirs (zenoh.connect).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "arcoord.component" (dict "root" . "component" "zenoh") }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "zenoh") | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" . "component" "zenoh") | nindent 6 }}
  policyTypes:
    - Ingress
    {{- if .Values.zenoh.connect }}
    - Egress
    {{- end }}
  ingress:
    - from:
        - podSelector:
            matchLabels:
              {{- include "arcoord.releaseSelectorLabels" . | nindent 14 }}
        {{- with $np.zenohPeers }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
      ports:
        - {protocol: TCP, port: zenoh}
  {{- with .Values.zenoh.connect }}
  egress:
    - ports:
        {{- range . }}
        - {protocol: TCP, port: {{ regexFind "[0-9]+$" . }}}
        {{- end }}
  {{- end }}
---
# The gateway: devices from anywhere (UDP video and IMU, WebSocket control); metrics from the monitoring namespaces.
# Its UDP answers to a device are replies of the device's flow, which the policies let out.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "arcoord.component" (dict "root" . "component" "gateway") }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "gateway") | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" . "component" "gateway") | nindent 6 }}
  policyTypes:
    - Ingress
  ingress:
    - ports:
        - {protocol: UDP, port: udp}
        - {protocol: TCP, port: http}
    {{- with $np.metricsFrom }}
    - from:
        {{- toYaml . | nindent 8 }}
      ports:
        - {protocol: TCP, port: metrics}
    {{- end }}
---
# The orchestrator: its API (devices' registration, admin, an ingress controller) from anywhere; metrics from the
# monitoring namespaces. Out: gRPC control of the pipeline pods and global maps, the Kubernetes API.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "arcoord.component" (dict "root" . "component" "orchestrator") }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" . "component" "orchestrator") | nindent 6 }}
  policyTypes:
    - Ingress
    {{- if $np.restrictEgress }}
    - Egress
    {{- end }}
  ingress:
    - ports:
        - {protocol: TCP, port: api}
    {{- with $np.metricsFrom }}
    - from:
        {{- toYaml . | nindent 8 }}
      ports:
        - {protocol: TCP, port: metrics}
    {{- end }}
  {{- if $np.restrictEgress }}
  egress:
    - to:
        - podSelector:
            matchLabels:
              {{- include "arcoord.selectorLabels" (dict "root" . "component" "pipeline") | nindent 14 }}
      ports:
        - {protocol: TCP, port: {{ $p.decoder.grpcPort }}}
        {{- range $p.engines }}
        - {protocol: TCP, port: {{ .grpcPort }}}
        {{- end }}
        - {protocol: TCP, port: {{ $p.selector.grpcPort }}}
    - to:
        - podSelector:
            matchLabels:
              {{- include "arcoord.selectorLabels" (dict "root" . "component" "globalmap") | nindent 14 }}
      ports:
        - {protocol: TCP, port: {{ .Values.globalmap.grpcPort }}}
    - to:
        {{- range $np.kubernetesApi.cidrs }}
        - ipBlock:
            cidr: {{ . }}
        {{- end }}
      ports:
        {{- range $np.kubernetesApi.ports }}
        - {protocol: TCP, port: {{ . }}}
        {{- end }}
  {{- end }}
---
# A device's pipeline pod (created by the orchestrator from the ConfigMap's template, with its labels): gRPC
# control (configure, stats, health) from the orchestrator only; metrics from the monitoring namespaces. Its
# containers talk to each other over the pod's loopback, which no policy filters.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "arcoord.component" (dict "root" . "component" "pipeline") }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "pipeline") | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" . "component" "pipeline") | nindent 6 }}
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchLabels:
              {{- include "arcoord.selectorLabels" (dict "root" . "component" "orchestrator") | nindent 14 }}
      ports:
        - {protocol: TCP, port: grpc-dec}
        {{- range $i, $e := $p.engines }}
        - {protocol: TCP, port: {{ printf "grpc-e%d" $i }}}
        {{- end }}
        - {protocol: TCP, port: grpc-sel}
    {{- with $np.metricsFrom }}
    - from:
        {{- toYaml . | nindent 8 }}
      ports:
        - {protocol: TCP, port: metrics-dec}
        {{- range $i, $e := $p.engines }}
        - {protocol: TCP, port: {{ printf "metrics-e%d" $i }}}
        {{- end }}
        - {protocol: TCP, port: metrics-sel}
    {{- end }}
---
# The global maps (one pod per space): gRPC (configure, stats, anchors) from the orchestrator; metrics from the
# monitoring namespaces.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "arcoord.component" (dict "root" . "component" "globalmap") }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "globalmap") | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" . "component" "globalmap") | nindent 6 }}
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchLabels:
              {{- include "arcoord.selectorLabels" (dict "root" . "component" "orchestrator") | nindent 14 }}
      ports:
        - {protocol: TCP, port: grpc}
    {{- with $np.metricsFrom }}
    - from:
        {{- toYaml . | nindent 8 }}
      ports:
        - {protocol: TCP, port: metrics}
    {{- end }}
{{- end }}
