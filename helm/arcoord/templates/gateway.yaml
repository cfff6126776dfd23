{{- /* The gateway: devices' UDP (video + IMU up, poses down) and WebSocket control; a LoadBalancer by default. */ -}}
{{- $name := include "arcoord.component" (dict "root" . "component" "gateway") }}
{{- $g := .Values.gateway }}
{{- $publicHost := required "gateway.publicHost is required: the address devices reach the gateway at (--set gateway.publicHost=...)" $g.publicHost }}
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "gateway") | nindent 4 }}
spec:
  replicas: {{ $g.replicas }}
  selector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" . "component" "gateway") | nindent 6 }}
  template:
    metadata:
      labels:
        {{- include "arcoord.labels" (dict "root" . "component" "gateway") | nindent 8 }}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: {{ $g.metricsPort | quote }}
        prometheus.io/path: /metrics
    spec:
      {{- with (include "arcoord.imagePullSecrets" .) }}
      {{- . | nindent 6 }}
      {{- end }}
      {{- with (include "arcoord.placement" (dict "root" . "tier" $g.tier)) }}
      {{- . | nindent 6 }}
      {{- end }}
      securityContext:
        {{- toYaml .Values.podSecurityContext | nindent 8 }}
      containers:
        - name: gateway
          image: {{ include "arcoord.image" (dict "root" . "image" $g.image) | quote }}
          imagePullPolicy: {{ .Values.global.imagePullPolicy }}
          env:
            {{- include "arcoord.commonEnv" . | nindent 12 }}
            - name: ARCOORD_UDP_PORT
              value: {{ $g.udpPort | quote }}
            - name: ARCOORD_HTTP_PORT
              value: {{ $g.httpPort | quote }}
            - name: ARCOORD_METRICS_PORT
              value: {{ $g.metricsPort | quote }}
            - name: ARCOORD_PUBLIC_HOST
              value: {{ $publicHost | quote }}
            - name: ARCOORD_MIN_PROTOCOL
              value: {{ $g.minProtocol | quote }}
            - name: ARCOORD_TOKEN_SECRET
              valueFrom:
                secretKeyRef:
                  name: {{ include "arcoord.secretName" . }}
                  key: token-secret
            {{- include "arcoord.tlsEnv" . | nindent 12 }}
          ports:
            - name: udp
              containerPort: {{ $g.udpPort }}
              protocol: UDP
            - name: http
              containerPort: {{ $g.httpPort }}
              protocol: TCP
            - name: metrics
              containerPort: {{ $g.metricsPort }}
              protocol: TCP
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
              {{- include "arcoord.probeScheme" . | nindent 14 }}
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
              {{- include "arcoord.probeScheme" . | nindent 14 }}
            periodSeconds: 10
            failureThreshold: 3
          securityContext:
            {{- toYaml .Values.containerSecurityContext | nindent 12 }}
          resources:
            {{- toYaml $g.resources | nindent 12 }}
          volumeMounts:
            {{- include "arcoord.tmpVolumeMount" . | nindent 12 }}
            {{- include "arcoord.tlsVolumeMount" . | nindent 12 }}
            {{- include "arcoord.busVolumeMount" (dict "root" . "volume" "bus") | nindent 12 }}
      volumes:
        - name: tmp
          emptyDir: {}
        {{- include "arcoord.tlsVolume" . | nindent 8 }}
        {{- include "arcoord.busVolume" (dict "root" . "role" "gateway") | nindent 8 }}
{{- /* A LoadBalancer mixes UDP and TCP from Kubernetes 1.24 (MixedProtocolLBService); before, two Services: give
them one address with the load balancer's shared-IP annotation (gateway.service.annotations, e.g. MetalLB's
metallb.universe.tf/allow-shared-ip), as devices are told one host for both. */}}
{{- $split := and (eq $g.service.type "LoadBalancer") (semverCompare "<1.24.0-0" .Capabilities.KubeVersion.Version) }}
{{- range $protocol := ternary (list "UDP" "TCP") (list "") $split }}
---
apiVersion: v1
kind: Service
metadata:
  name: {{ ternary (printf "%s-udp" $name) $name (eq $protocol "UDP") }}
  labels:
    {{- include "arcoord.labels" (dict "root" $ "component" "gateway") | nindent 4 }}
  {{- with $g.service.annotations }}
  annotations:
    {{- toYaml . | nindent 4 }}
  {{- end }}
spec:
  type: {{ $g.service.type }}
  {{- if and (ne $g.service.type "ClusterIP") $g.service.externalTrafficPolicy }}
  externalTrafficPolicy: {{ $g.service.externalTrafficPolicy }}
  {{- end }}
  {{- if gt (int $g.replicas) 1 }}
  sessionAffinity: ClientIP
  {{- end }}
  selector:
    {{- include "arcoord.selectorLabels" (dict "root" $ "component" "gateway") | nindent 4 }}
  # Only the device-facing ports: /metrics stays inside the cluster (Prometheus scrapes the pods).
  ports:
    {{- if ne $protocol "TCP" }}
    - name: udp
      port: {{ $g.udpPort }}
      targetPort: udp
      protocol: UDP
    {{- end }}
    {{- if ne $protocol "UDP" }}
    - name: http
      port: {{ $g.httpPort }}
      targetPort: http
      protocol: TCP
    {{- end }}
{{- end }}
