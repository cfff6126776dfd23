{{/* Names, labels and the small pieces every template of the chart shares. */}}

{{/* <release>-arcoord, or the release name when it already says arcoord; at most 63 characters. */}}
{{- define "arcoord.fullname" -}}
{{- if contains .Chart.Name .Release.Name -}}
{{- .Release.Name | trunc 63 | trimSuffix "-" -}}
{{- else -}}
{{- printf "%s-%s" .Release.Name .Chart.Name | trunc 63 | trimSuffix "-" -}}
{{- end -}}
{{- end -}}

{{/* The name of one component's objects: arcoord.component (dict "root" $ "component" "gateway"). */}}
{{- define "arcoord.component" -}}
{{- printf "%s-%s" (include "arcoord.fullname" .root | trunc 50 | trimSuffix "-") .component -}}
{{- end -}}

{{- define "arcoord.selectorLabels" -}}
app.kubernetes.io/name: {{ .root.Chart.Name }}
app.kubernetes.io/instance: {{ .root.Release.Name }}
app.kubernetes.io/component: {{ .component }}
{{- end -}}

{{- define "arcoord.labels" -}}
{{ include "arcoord.selectorLabels" . }}
app.kubernetes.io/part-of: arcoord
app.kubernetes.io/version: {{ .root.Chart.AppVersion | quote }}
app.kubernetes.io/managed-by: {{ .root.Release.Service }}
helm.sh/chart: {{ printf "%s-%s" .root.Chart.Name .root.Chart.Version | replace "+" "_" }}
{{- end -}}

{{/* An image reference: arcoord.image (dict "root" $ "image" .Values.gateway.image). */}}
{{- define "arcoord.image" -}}
{{- $registry := .root.Values.global.imageRegistry -}}
{{- $tag := .image.tag | default .root.Values.global.imageTag | default .root.Chart.AppVersion -}}
{{- if $registry -}}
{{- printf "%s/%s:%s" (trimSuffix "/" $registry) .image.repository $tag -}}
{{- else -}}
{{- printf "%s:%s" .image.repository $tag -}}
{{- end -}}
{{- end -}}

{{/* nodeSelector and tolerations of a tier: arcoord.placement (dict "root" $ "tier" "edge"). */}}
{{- define "arcoord.placement" -}}
{{- $tier := index .root.Values.tiers .tier | required (printf "tiers.%s is not defined" .tier) -}}
{{- with $tier.nodeSelector }}
nodeSelector:
  {{- toYaml . | nindent 2 }}
{{- end }}
{{- with $tier.tolerations }}
tolerations:
  {{- toYaml . | nindent 2 }}
{{- end }}
{{- end -}}

{{- define "arcoord.imagePullSecrets" -}}
{{- with .Values.global.imagePullSecrets }}
imagePullSecrets:
  {{- toYaml . | nindent 2 }}
{{- end }}
{{- end -}}

{{- define "arcoord.secretName" -}}
{{- .Values.secrets.existingSecret | default (include "arcoord.component" (dict "root" . "component" "secrets")) -}}
{{- end -}}

{{/* The Zenoh endpoint every arcoord service connects to as a client. */}}
{{- define "arcoord.busScheme" -}}
{{- ternary "tls" "tcp" (.Values.bus.tls.enabled | default false) -}}
{{- end -}}

{{- define "arcoord.zenohEndpoint" -}}
{{- printf "%s/%s:%d" (include "arcoord.busScheme" .) (include "arcoord.component" (dict "root" . "component" "zenoh")) (int .Values.zenoh.port) -}}
{{- end -}}

{{/* Environment every arcoord container of the chart's own (static) pods gets: logging, bind address, the shared
router. */}}
{{- define "arcoord.commonEnv" -}}
- name: ARCOORD_LOG_LEVEL
  value: {{ .Values.global.logLevel | quote }}
- name: ARCOORD_HOST
  value: "0.0.0.0"
- name: ARCOORD_BUS__MODE
  value: client
- name: ARCOORD_BUS__CONNECT
  value: {{ include "arcoord.zenohEndpoint" . | quote }}
{{- include "arcoord.busTlsEnv" . }}
{{- end -}}

{{/* The same for a container of a tenant's pod (a device's pipeline, a space's global map): on an authenticated bus
it reaches the bus only through the pod's own router. */}}
{{- define "arcoord.tenantEnv" -}}
{{- if .Values.bus.tls.enabled -}}
- name: ARCOORD_LOG_LEVEL
  value: {{ .Values.global.logLevel | quote }}
- name: ARCOORD_HOST
  value: "0.0.0.0"
- name: ARCOORD_BUS__MODE
  value: client
- name: ARCOORD_BUS__CONNECT
  value: {{ printf "tls/localhost:%d" (int .Values.bus.router.port) | quote }}
{{- include "arcoord.busTlsEnv" . }}
{{- else -}}
{{- include "arcoord.commonEnv" . }}
{{- end -}}
{{- end -}}

{{/* The bus: the Secret of its CA and static certificates, and each container's TLS settings, mount and volume. */}}
{{- define "arcoord.busSecretName" -}}
{{- .Values.bus.tls.existingSecret | default (include "arcoord.component" (dict "root" . "component" "bus")) -}}
{{- end -}}

{{- define "arcoord.busTlsEnv" -}}
{{- if .Values.bus.tls.enabled }}
- name: ARCOORD_BUS__TLS_CA
  value: /run/arcoord/bus/ca.pem
- name: ARCOORD_BUS__TLS_CERT
  value: /run/arcoord/bus/service.pem
- name: ARCOORD_BUS__TLS_KEY
  value: /run/arcoord/bus/service.key
{{- end }}
{{- end -}}

{{/* arcoord.busVolumeMount (dict "root" $ "volume" "bus"): a container's bus files at /run/arcoord/bus. */}}
{{- define "arcoord.busVolumeMount" -}}
{{- if .root.Values.bus.tls.enabled }}
- name: {{ .volume }}
  mountPath: /run/arcoord/bus
  readOnly: true
{{- end }}
{{- end -}}

{{/* arcoord.busVolume (dict "root" $ "role" "gateway"): the CA's certificate and the role's own certificate and key
from the chart's bus Secret (the orchestrator's also the CA's key, to issue the tenants' certificates). */}}
{{- define "arcoord.busVolume" -}}
{{- if .root.Values.bus.tls.enabled }}
- name: bus
  secret:
    secretName: {{ include "arcoord.busSecretName" .root }}
    defaultMode: 0440
    items:
      - {key: ca.pem, path: ca.pem}
      - {key: {{ printf "%s.pem" .role }}, path: service.pem}
      - {key: {{ printf "%s.key" .role }}, path: service.key}
{{- end }}
{{- end -}}

{{/* arcoord.tenantBusVolume (dict "root" $ "container" "decoder"): a tenant pod container's files, from the Secret
the orchestrator issues with the pod (it fills in secretName). */}}
{{- define "arcoord.tenantBusVolume" -}}
{{- if .root.Values.bus.tls.enabled }}
- name: {{ printf "bus-%s" .container | trunc 63 | trimSuffix "-" }}
  secret:
    secretName: ""
    defaultMode: 0440
    items:
      - {key: ca.pem, path: ca.pem}
      - {key: {{ printf "%s.pem" .container }}, path: service.pem}
      - {key: {{ printf "%s.key" .container }}, path: service.key}
      {{- if eq .container "router" }}
      - {key: router.json, path: router.json}
      {{- end }}
{{- end }}
{{- end -}}

{{/* arcoord.tenantRouter (dict "root" $ "image" ...): a tenant pod's own router, first among its containers: the
kubelet starts the others once its postStart hook has seen it listen. The orchestrator writes its configuration
(router.json: its listen endpoint and upstream as its env says, TLS, the tenant's access rules). */}}
{{- define "arcoord.tenantRouter" -}}
{{- if .root.Values.bus.tls.enabled }}
{{- $r := .root.Values.bus.router -}}
- name: router
  image: {{ include "arcoord.image" (dict "root" .root "image" .image) | quote }}
  imagePullPolicy: {{ .root.Values.global.imagePullPolicy }}
  command: [python, -m, arcoord.common.busrouter, /run/arcoord/bus/router.json]
  env:
    - name: ARCOORD_BUS__LISTEN
      value: {{ printf "tls/127.0.0.1:%d" (int $r.port) | quote }}
    - name: ARCOORD_BUS__CONNECT
      value: {{ include "arcoord.zenohEndpoint" .root | quote }}
  lifecycle:
    postStart:
      exec:
        command:
          - python
          - -c
          - |
            import socket, time
            for _ in range(600):
                try:
                    socket.create_connection(("127.0.0.1", {{ int $r.port }}), 0.5).close()
                    break
                except OSError:
                    time.sleep(0.1)
  securityContext:
    {{- toYaml .root.Values.containerSecurityContext | nindent 4 }}
  resources:
    {{- toYaml $r.resources | nindent 4 }}
  volumeMounts:
    - {name: bus-router, mountPath: /run/arcoord/bus, readOnly: true}
{{- end }}
{{- end -}}

{{/* Writable /tmp for containers with a read-only root filesystem. */}}
{{/* TLS at the edges (tls.secretName): the settings, the mount and the volume of its certificate. */}}
{{- define "arcoord.tlsEnv" -}}
{{- if .Values.tls.secretName }}
- name: ARCOORD_TLS_CERT
  value: /run/arcoord/tls/tls.crt
- name: ARCOORD_TLS_KEY
  value: /run/arcoord/tls/tls.key
{{- end }}
{{- end -}}

{{- define "arcoord.tlsVolumeMount" -}}
{{- if .Values.tls.secretName }}
- name: tls
  mountPath: /run/arcoord/tls
  readOnly: true
{{- end }}
{{- end -}}

{{- define "arcoord.tlsVolume" -}}
{{- if .Values.tls.secretName }}
- name: tls
  secret:
    secretName: {{ .Values.tls.secretName }}
    defaultMode: 0440
{{- end }}
{{- end -}}

{{- define "arcoord.probeScheme" -}}
{{- if .Values.tls.secretName }}
scheme: HTTPS
{{- end }}
{{- end -}}

{{- define "arcoord.tmpVolumeMount" -}}
- name: tmp
  mountPath: /tmp
{{- end -}}

{{/* The router's configuration (JSON5): the settings of deploy/zenoh/router.json5. */}}
{{- define "arcoord.zenohConfig" -}}
{
  mode: "router",
  listen: { endpoints: ["{{ include "arcoord.busScheme" . }}/0.0.0.0:{{ .Values.zenoh.port }}"] },
  {{- with .Values.zenoh.connect }}
  connect: { endpoints: {{ toJson . }} },
  {{- end }}
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  adminspace: { enabled: true, permissions: { read: true, write: false } },
  plugins: { rest: { http_port: "127.0.0.1:8000" } },
  {{- if .Values.bus.tls.enabled }}
  // arcoord.common.bustls.tls_entries: mutual TLS on every link, TLS links only
  transport: { link: { protocols: ["tls"], tls: {
    root_ca_certificate: "/run/arcoord/bus/ca.pem", enable_mtls: true,
    listen_certificate: "/run/arcoord/bus/service.pem", listen_private_key: "/run/arcoord/bus/service.key",
    connect_certificate: "/run/arcoord/bus/service.pem", connect_private_key: "/run/arcoord/bus/service.key",
    close_link_on_expiration: true, verify_name_on_connect: true,
  } } },
  // arcoord.common.busacl.shared_router_acl(): roles, not devices (a test keeps the file equal to it)
  access_control: {{ .Files.Get "files/shared-router-acl.json" | trim | nindent 2 }},
  {{- end }}
}
{{- end -}}

{{/* A gRPC health probe of the container's port: Kubernetes' own where it has one (beta from 1.24, GA 1.27), else
the images' health check (deploy/healthcheck.py, the same grpc.health.v1 check). */}}
{{- define "arcoord.grpcProbe" -}}
{{- /* Kubernetes' own cannot present a certificate: on an authenticated bus the health check (with the service's) */ -}}
{{- if and (semverCompare ">=1.24.0-0" .root.Capabilities.KubeVersion.Version) (not .root.Values.bus.tls.enabled) -}}
grpc:
  port: {{ .port }}
{{- else -}}
exec:
  command: [python, /opt/arcoord/healthcheck.py, grpc]
timeoutSeconds: 5
{{- end -}}
{{- end -}}

{{/* The pipeline pod of one device (before the orchestrator fills in the device): see templates/pipeline.yaml. */}}
{{- define "arcoord.pipelinePod" -}}
{{- $p := .Values.pipeline -}}
{{- $engineNames := list -}}
{{- range $p.engines }}{{ $engineNames = append $engineNames .name }}{{ end -}}
apiVersion: v1
kind: Pod
metadata:
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "pipeline") | nindent 4 }}
  annotations:
    # Scraped by container port: every container names its metrics port metrics-* (deploy/prometheus/kubernetes.yml).
    prometheus.io/scrape: "true"
spec:
  restartPolicy: Always
  enableServiceLinks: false
  automountServiceAccountToken: false
  {{- with (include "arcoord.imagePullSecrets" .) }}
  {{- . | nindent 2 }}
  {{- end }}
  {{- with (include "arcoord.placement" (dict "root" . "tier" $p.tier)) }}
  {{- . | nindent 2 }}
  {{- end }}
  securityContext:
    {{- toYaml .Values.podSecurityContext | nindent 4 }}
  containers:
    {{- include "arcoord.tenantRouter" (dict "root" . "image" $p.decoder.image) | nindent 4 }}
    - name: decoder
      image: {{ include "arcoord.image" (dict "root" . "image" $p.decoder.image) | quote }}
      imagePullPolicy: {{ .Values.global.imagePullPolicy }}
      env:
        {{- include "arcoord.tenantEnv" . | nindent 8 }}
        - {name: ARCOORD_SPACE, value: ""}
        - {name: ARCOORD_DEVICE, value: ""}
        - {name: ARCOORD_WIDTH, value: ""}
        - {name: ARCOORD_HEIGHT, value: ""}
        - {name: ARCOORD_CALIBRATION, value: ""}
        - name: ARCOORD_GRPC_PORT
          value: {{ $p.decoder.grpcPort | quote }}
        - name: ARCOORD_METRICS_PORT
          value: {{ $p.decoder.metricsPort | quote }}
      ports:
        - {name: grpc-dec, containerPort: {{ $p.decoder.grpcPort }}, protocol: TCP}
        - {name: metrics-dec, containerPort: {{ $p.decoder.metricsPort }}, protocol: TCP}
      readinessProbe:
        {{- include "arcoord.grpcProbe" (dict "root" . "port" $p.decoder.grpcPort) | nindent 8 }}
        periodSeconds: 2
      securityContext:
        {{- toYaml .Values.containerSecurityContext | nindent 8 }}
      resources:
        {{- toYaml $p.decoder.resources | nindent 8 }}
      volumeMounts:
        - {name: shm, mountPath: /dev/shm}
        - {name: tmp, mountPath: /tmp}
        {{- include "arcoord.busVolumeMount" (dict "root" . "volume" "bus-decoder") | nindent 8 }}
    {{- range $i, $e := $p.engines }}
    {{- $container := printf "engine-%s" $e.name | trunc 63 | trimSuffix "-" }}
    - name: {{ $container }}
      image: {{ include "arcoord.image" (dict "root" $ "image" $e.image) | quote }}
      imagePullPolicy: {{ $.Values.global.imagePullPolicy }}
      env:
        {{- include "arcoord.tenantEnv" $ | nindent 8 }}
        - {name: ARCOORD_SPACE, value: ""}
        - {name: ARCOORD_DEVICE, value: ""}
        - {name: ARCOORD_CALIBRATION, value: ""}
        - name: ARCOORD_ENGINE
          value: {{ $e.name | quote }}
        - name: ARCOORD_GRPC_PORT
          value: {{ $e.grpcPort | quote }}
        - name: ARCOORD_METRICS_PORT
          value: {{ $e.metricsPort | quote }}
      ports:
        - {name: {{ printf "grpc-e%d" $i }}, containerPort: {{ $e.grpcPort }}, protocol: TCP}
        - {name: {{ printf "metrics-e%d" $i }}, containerPort: {{ $e.metricsPort }}, protocol: TCP}
      # Starting the engine takes a few seconds (ORB-SLAM3 loads its vocabulary).
      startupProbe:
        {{- include "arcoord.grpcProbe" (dict "root" $ "port" $e.grpcPort) | nindent 8 }}
        periodSeconds: 2
        failureThreshold: 60
      readinessProbe:
        {{- include "arcoord.grpcProbe" (dict "root" $ "port" $e.grpcPort) | nindent 8 }}
        periodSeconds: 2
      securityContext:
        {{- toYaml $.Values.containerSecurityContext | nindent 8 }}
      resources:
        {{- toYaml $e.resources | nindent 8 }}
      volumeMounts:
        - {name: shm, mountPath: /dev/shm}
        - {name: tmp, mountPath: /tmp}
        {{- include "arcoord.busVolumeMount" (dict "root" $ "volume" (printf "bus-%s" $container | trunc 63 | trimSuffix "-")) | nindent 8 }}
    {{- end }}
    - name: selector
      image: {{ include "arcoord.image" (dict "root" . "image" $p.selector.image) | quote }}
      imagePullPolicy: {{ .Values.global.imagePullPolicy }}
      env:
        {{- include "arcoord.tenantEnv" . | nindent 8 }}
        - {name: ARCOORD_SPACE, value: ""}
        - {name: ARCOORD_DEVICE, value: ""}
        - {name: ARCOORD_CALIBRATION, value: ""}
        # the engines of the device, in its preset's order of preference (of {{ join "," $engineNames }})
        - {name: ARCOORD_ENGINES, value: ""}
        - name: ARCOORD_SELECTOR_MODEL
          value: {{ $p.selector.model | quote }}
        - name: ARCOORD_GRPC_PORT
          value: {{ $p.selector.grpcPort | quote }}
        - name: ARCOORD_METRICS_PORT
          value: {{ $p.selector.metricsPort | quote }}
      ports:
        - {name: grpc-sel, containerPort: {{ $p.selector.grpcPort }}, protocol: TCP}
        - {name: metrics-sel, containerPort: {{ $p.selector.metricsPort }}, protocol: TCP}
      readinessProbe:
        {{- include "arcoord.grpcProbe" (dict "root" . "port" $p.selector.grpcPort) | nindent 8 }}
        periodSeconds: 2
      securityContext:
        {{- toYaml .Values.containerSecurityContext | nindent 8 }}
      resources:
        {{- toYaml $p.selector.resources | nindent 8 }}
      volumeMounts:
        - {name: shm, mountPath: /dev/shm}
        - {name: tmp, mountPath: /tmp}
        {{- include "arcoord.busVolumeMount" (dict "root" . "volume" "bus-selector") | nindent 8 }}
  volumes:
    - name: shm
      emptyDir:
        medium: Memory
        sizeLimit: {{ $p.shmSizeLimit }}
    - name: tmp
      emptyDir: {}
    {{- include "arcoord.tenantBusVolume" (dict "root" . "container" "router") | nindent 4 }}
    {{- include "arcoord.tenantBusVolume" (dict "root" . "container" "decoder") | nindent 4 }}
    {{- range $p.engines }}
    {{- include "arcoord.tenantBusVolume" (dict "root" $ "container" (printf "engine-%s" .name | trunc 63 | trimSuffix "-")) | nindent 4 }}
    {{- end }}
    {{- include "arcoord.tenantBusVolume" (dict "root" . "container" "selector") | nindent 4 }}
{{- end -}}
