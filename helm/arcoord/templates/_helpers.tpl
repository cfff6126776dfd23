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
{{- define "arcoord.zenohEndpoint" -}}
{{- printf "tcp/%s:%d" (include "arcoord.component" (dict "root" . "component" "zenoh")) (int .Values.zenoh.port) -}}
{{- end -}}

{{/* Environment every arcoord container gets: logging, bind address, the bus. */}}
{{- define "arcoord.commonEnv" -}}
- name: ARCOORD_LOG_LEVEL
  value: {{ .Values.global.logLevel | quote }}
- name: ARCOORD_HOST
  value: "0.0.0.0"
- name: ARCOORD_BUS__MODE
  value: client
- name: ARCOORD_BUS__CONNECT
  value: {{ include "arcoord.zenohEndpoint" . | quote }}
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
  listen: { endpoints: ["tcp/0.0.0.0:{{ .Values.zenoh.port }}"] },
  {{- with .Values.zenoh.connect }}
  connect: { endpoints: {{ toJson . }} },
  {{- end }}
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  adminspace: { enabled: true, permissions: { read: true, write: false } },
  plugins: { rest: { http_port: "127.0.0.1:8000" } },
}
{{- end -}}

{{/* A gRPC health probe of the container's port: Kubernetes' own where it has one (beta from 1.24, GA 1.27), else
the images' health check (deploy/healthcheck.py, the same grpc.health.v1 check). */}}
{{- define "arcoord.grpcProbe" -}}
{{- if semverCompare ">=1.24.0-0" .root.Capabilities.KubeVersion.Version -}}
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
    - name: decoder
      image: {{ include "arcoord.image" (dict "root" . "image" $p.decoder.image) | quote }}
      imagePullPolicy: {{ .Values.global.imagePullPolicy }}
      env:
        {{- include "arcoord.commonEnv" . | nindent 8 }}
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
    {{- range $i, $e := $p.engines }}
    - name: {{ printf "engine-%s" $e.name | trunc 63 | trimSuffix "-" }}
      image: {{ include "arcoord.image" (dict "root" $ "image" $e.image) | quote }}
      imagePullPolicy: {{ $.Values.global.imagePullPolicy }}
      env:
        {{- include "arcoord.commonEnv" $ | nindent 8 }}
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
    {{- end }}
    - name: selector
      image: {{ include "arcoord.image" (dict "root" . "image" $p.selector.image) | quote }}
      imagePullPolicy: {{ .Values.global.imagePullPolicy }}
      env:
        {{- include "arcoord.commonEnv" . | nindent 8 }}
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
  volumes:
    - name: shm
      emptyDir:
        medium: Memory
        sizeLimit: {{ $p.shmSizeLimit }}
    - name: tmp
      emptyDir: {}
{{- end -}}
