{{- /* The Zenoh router: every arcoord service (static or per device) is its client. */ -}}
{{- $name := include "arcoord.component" (dict "root" . "component" "zenoh") }}
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "zenoh") | nindent 4 }}
data:
  # The same settings as deploy/zenoh/router.json5 (a test keeps them equal): clients name the router, so no
  # multicast scouting; the REST plugin (on the pod's loopback, port 8000) answers the probes from inside.
  router.json5: |
    {{- include "arcoord.zenohConfig" . | nindent 4 }}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "zenoh") | nindent 4 }}
spec:
  replicas: 1
  selector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" . "component" "zenoh") | nindent 6 }}
  template:
    metadata:
      labels:
        {{- include "arcoord.labels" (dict "root" . "component" "zenoh") | nindent 8 }}
      annotations:
        checksum/config: {{ include "arcoord.zenohConfig" . | sha256sum }}
    spec:
      {{- with (include "arcoord.placement" (dict "root" . "tier" .Values.zenoh.tier)) }}
      {{- . | nindent 6 }}
      {{- end }}
      securityContext:
        {{- toYaml .Values.podSecurityContext | nindent 8 }}
      containers:
        - name: zenoh
          image: {{ printf "%s:%s" .Values.zenoh.image.repository .Values.zenoh.image.tag | quote }}
          imagePullPolicy: {{ .Values.global.imagePullPolicy }}
          args: ["-c", "/etc/zenoh/router.json5"]
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: zenoh
              containerPort: {{ .Values.zenoh.port }}
              protocol: TCP
          readinessProbe:
            # the REST plugin listens on the pod's loopback only (it accepts PUTs): asked from inside
            exec:
              command: ["wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
          securityContext:
            {{- toYaml .Values.containerSecurityContext | nindent 12 }}
          resources:
            {{- toYaml .Values.zenoh.resources | nindent 12 }}
          volumeMounts:
            - name: config
              mountPath: /etc/zenoh
              readOnly: true
            {{- include "arcoord.busVolumeMount" (dict "root" . "volume" "bus") | nindent 12 }}
      volumes:
        - name: config
          configMap:
            name: {{ $name }}
        {{- include "arcoord.busVolume" (dict "root" . "role" "router") | nindent 8 }}
---
apiVersion: v1
kind: Service
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "zenoh") | nindent 4 }}
  {{- with .Values.zenoh.service.annotations }}
  annotations:
    {{- toYaml . | nindent 4 }}
  {{- end }}
spec:
  # LoadBalancer where other clusters' routers link to this one (their zenoh.connect)
  type: {{ .Values.zenoh.service.type }}
  selector:
    {{- include "arcoord.selectorLabels" (dict "root" . "component" "zenoh") | nindent 4 }}
  ports:
    - name: zenoh
      port: {{ .Values.zenoh.port }}
      targetPort: zenoh
      protocol: TCP
