{{- /* The global map: one StatefulSet (one replica, its state on a PersistentVolumeClaim) and one gRPC Service per
space of globalmap.spaces. It places every device of its space in the space's frame (keyframes, the pose graph,
alignments) and keeps the space's anchors, in an SQLite file on its volume, encrypted with the store key. */ -}}
{{- $m := .Values.globalmap }}
{{- range $i, $space := $m.spaces }}
{{- if not (regexMatch "^[a-z0-9]([-a-z0-9]{0,38}[a-z0-9])?$" $space) }}
{{- fail (printf "globalmap.spaces[%d] %q: a space with a global map here must be 1-40 lowercase letters, digits or '-' (it names Kubernetes objects)" $i $space) }}
{{- end }}
{{- $name := include "arcoord.component" (dict "root" $ "component" (printf "globalmap-%s" $space)) | trunc 63 | trimSuffix "-" }}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" $ "component" "globalmap") | nindent 4 }}
    arcoord.io/space: {{ $space | quote }}
spec:
  # One global map per space: a second replica would hold a second, diverging map.
  replicas: 1
  serviceName: {{ $name }}
  podManagementPolicy: OrderedReady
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
            - name: ARCOORD_STORE_PATH
              value: /var/lib/arcoord/globalmap.sqlite
            - name: ARCOORD_STORE_KEY
              valueFrom:
                secretKeyRef:
                  name: {{ include "arcoord.secretName" $ }}
                  key: store-key
            - name: ARCOORD_VOCABULARY
              value: /opt/arcoord/orb_vocabulary.txt
            - name: ARCOORD_MAX_ANCHORS
              value: {{ $m.maxAnchors | quote }}
            - name: ARCOORD_ANCHOR_TTL_S
              value: {{ $m.anchorTtlS | quote }}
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
            - name: state
              mountPath: /var/lib/arcoord
      volumes:
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: state
        labels:
          {{- include "arcoord.selectorLabels" (dict "root" $ "component" "globalmap") | nindent 10 }}
          arcoord.io/space: {{ $space | quote }}
      spec:
        accessModes: [ReadWriteOnce]
        {{- with $m.storage.storageClassName }}
        storageClassName: {{ . | quote }}
        {{- end }}
        resources:
          requests:
            storage: {{ $m.storage.size | quote }}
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
