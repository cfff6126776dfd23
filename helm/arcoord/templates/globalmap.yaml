{{- /* The global map: one Deployment (one replica) and one gRPC Service per space of globalmap.spaces. It stores
the keyframes of every device of its space and the space's anchors; it estimates no alignments yet. */ -}}
{{- $m := .Values.globalmap }}
{{- range $i, $space := $m.spaces }}
{{- if not (regexMatch "^[a-z0-9]([-a-z0-9]{0,38}[a-z0-9])?$" $space) }}
{{- fail (printf "globalmap.spaces[%d] %q: a space with a global map here must be 1-40 lowercase letters, digits or '-' (it names Kubernetes objects)" $i $space) }}
{{- end }}
{{- $name := include "arcoord.component" (dict "root" $ "component" (printf "globalmap-%s" $space)) | trunc 63 | trimSuffix "-" }}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" $ "component" "globalmap") | nindent 4 }}
    arcoord.io/space: {{ $space | quote }}
spec:
  # One global map per space: a second replica would hold a second, diverging map.
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" $ "component" "globalmap") | nindent 6 }}
      arcoord.io/space: {{ $space | quote }}
  template:
    metadata:
      labels:
        {{- include "arcoord.labels" (dict "root" $ "component" "globalmap") | nindent 8 }}
        arcoord.io/space: {{ $space | quote }}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: {{ $m.metricsPort | quote }}
        prometheus.io/path: /metrics
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      {{- with (include "arcoord.imagePullSecrets" $) }}
      {{- . | nindent 6 }}
      {{- end }}
      {{- with (include "arcoord.placement" (dict "root" $ "tier" $m.tier)) }}
      {{- . | nindent 6 }}
      {{- end }}
      securityContext:
        {{- toYaml $.Values.podSecurityContext | nindent 8 }}
      containers:
        - name: globalmap
          image: {{ include "arcoord.image" (dict "root" $ "image" $m.image) | quote }}
          imagePullPolicy: {{ $.Values.global.imagePullPolicy }}
          env:
            {{- include "arcoord.commonEnv" $ | nindent 12 }}
            - name: ARCOORD_SPACE
              value: {{ $space | quote }}
            - name: ARCOORD_MAX_KEYFRAMES_PER_MAP
              value: {{ $m.maxKeyframesPerMap | quote }}
            - name: ARCOORD_GRPC_PORT
              value: {{ $m.grpcPort | quote }}
            - name: ARCOORD_METRICS_PORT
              value: {{ $m.metricsPort | quote }}
          ports:
            - name: grpc
              containerPort: {{ $m.grpcPort }}
              protocol: TCP
            - name: metrics
              containerPort: {{ $m.metricsPort }}
              protocol: TCP
          readinessProbe:
            grpc:
              port: {{ $m.grpcPort }}
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: {{ $m.grpcPort }}
            periodSeconds: 10
            failureThreshold: 3
          securityContext:
            {{- toYaml $.Values.containerSecurityContext | nindent 12 }}
          resources:
            {{- toYaml $m.resources | nindent 12 }}
          volumeMounts:
            {{- include "arcoord.tmpVolumeMount" $ | nindent 12 }}
      volumes:
        - name: tmp
          emptyDir: {}
---
# gRPC control (Configure, Stats, health) of the space's global map, for the orchestrator; /metrics stays on the pod.
apiVersion: v1
kind: Service
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" $ "component" "globalmap") | nindent 4 }}
    arcoord.io/space: {{ $space | quote }}
spec:
  type: ClusterIP
  selector:
    {{- include "arcoord.selectorLabels" (dict "root" $ "component" "globalmap") | nindent 4 }}
    arcoord.io/space: {{ $space | quote }}
  ports:
    - name: grpc
      port: {{ $m.grpcPort }}
      targetPort: grpc
      protocol: TCP
{{- end }}
