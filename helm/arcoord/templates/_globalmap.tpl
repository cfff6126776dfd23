{{/* A space's global map pod and its store's claim, before the orchestrator fills in the space: see
templates/pipeline.yaml. One per space, started when the space is created (by its first device's registration or
POST /v1/spaces); it places every device of its space in one frame and keeps the space's anchors, in an SQLite
file on its claim, encrypted with the store key. */}}
{{- define "arcoord.globalmapPod" -}}
{{- $m := .Values.globalmap -}}
apiVersion: v1
kind: Pod
metadata:
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "globalmap") | nindent 4 }}
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/port: {{ $m.metricsPort | quote }}
    prometheus.io/path: /metrics
spec:
  restartPolicy: Always
  enableServiceLinks: false
  automountServiceAccountToken: false
  {{- with (include "arcoord.imagePullSecrets" .) }}
  {{- . | nindent 2 }}
  {{- end }}
  {{- with (include "arcoord.placement" (dict "root" . "tier" $m.tier)) }}
  {{- . | nindent 2 }}
  {{- end }}
  securityContext:
    {{- toYaml .Values.podSecurityContext | nindent 4 }}
  containers:
    {{- include "arcoord.tenantRouter" (dict "root" . "image" $m.image) | nindent 4 }}
    - name: globalmap
      image: {{ include "arcoord.image" (dict "root" . "image" $m.image) | quote }}
      imagePullPolicy: {{ .Values.global.imagePullPolicy }}
      env:
        {{- include "arcoord.tenantEnv" . | nindent 8 }}
        - {name: ARCOORD_SPACE, value: ""}
        - {name: ARCOORD_MAX_ANCHORS, value: ""}
        - {name: ARCOORD_ANCHOR_TTL_S, value: ""}
        - name: ARCOORD_MAX_KEYFRAMES_PER_MAP
          value: {{ $m.maxKeyframesPerMap | quote }}
        - name: ARCOORD_STORE_PATH
          value: /var/lib/arcoord/globalmap.sqlite
        - name: ARCOORD_STORE_KEY
          valueFrom:
            secretKeyRef:
              name: {{ include "arcoord.secretName" . }}
              key: store-key
        - name: ARCOORD_VOCABULARY
          value: /opt/arcoord/orb_vocabulary.txt
        - name: ARCOORD_GRPC_PORT
          value: {{ $m.grpcPort | quote }}
        - name: ARCOORD_METRICS_PORT
          value: {{ $m.metricsPort | quote }}
      ports:
        - {name: grpc, containerPort: {{ $m.grpcPort }}, protocol: TCP}
        - {name: metrics, containerPort: {{ $m.metricsPort }}, protocol: TCP}
      readinessProbe:
        {{- include "arcoord.grpcProbe" (dict "root" . "port" $m.grpcPort) | nindent 8 }}
        periodSeconds: 5
      livenessProbe:
        {{- include "arcoord.grpcProbe" (dict "root" . "port" $m.grpcPort) | nindent 8 }}
        periodSeconds: 10
        failureThreshold: 3
      securityContext:
        {{- toYaml .Values.containerSecurityContext | nindent 8 }}
      resources:
        {{- toYaml $m.resources | nindent 8 }}
      volumeMounts:
        - {name: tmp, mountPath: /tmp}
        - {name: store, mountPath: /var/lib/arcoord}
        {{- include "arcoord.busVolumeMount" (dict "root" . "volume" "bus-globalmap") | nindent 8 }}
  volumes:
    - name: tmp
      emptyDir: {}
    # the orchestrator points it at the space's claim (globalmap-pvc.yaml), or an emptyDir without one
    - name: store
      emptyDir: {}
    {{- include "arcoord.tenantBusVolume" (dict "root" . "container" "router") | nindent 4 }}
    {{- include "arcoord.tenantBusVolume" (dict "root" . "container" "globalmap") | nindent 4 }}
{{- end -}}

{{- define "arcoord.globalmapClaim" -}}
{{- $m := .Values.globalmap -}}
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "globalmap") | nindent 4 }}
spec:
  accessModes: [ReadWriteOnce]
  {{- with $m.storage.storageClassName }}
  storageClassName: {{ . | quote }}
  {{- end }}
  resources:
    requests:
      storage: {{ $m.storage.size | quote }}
{{- end -}}
