{{- /* The orchestrator: admin REST API and device registration; creates each device's pipeline pod. */ -}}
{{- $name := include "arcoord.component" (dict "root" . "component" "orchestrator") }}
{{- $o := .Values.orchestrator }}
{{- $g := .Values.gateway }}
apiVersion: v1
kind: ServiceAccount
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
automountServiceAccountToken: true
---
# What the kubernetes backend does, in its own namespace only: a ConfigMap per device and per space (the record it
# rebuilds itself from), the pods they own (pipelines, global maps), and the global maps' claims.
apiVersion: rbac.authorization.k8s.io/v1
kind: Role
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
rules:
  - apiGroups: [""]
    resources: ["configmaps"]
    verbs: ["create", "delete", "get", "list", "patch"]
  - apiGroups: [""]
    resources: ["pods"]
    verbs: ["create", "delete", "get", "list"]
  - apiGroups: [""]
    resources: ["persistentvolumeclaims"]
    verbs: ["create", "delete"]
  # each pod's bus certificates (an authenticated bus), owned with the pod: created, never read back or listed
  - apiGroups: [""]
    resources: ["secrets"]
    verbs: ["create"]
---
apiVersion: rbac.authorization.k8s.io/v1
kind: RoleBinding
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: Role
  name: {{ $name }}
subjects:
  - kind: ServiceAccount
    name: {{ $name }}
    namespace: {{ .Release.Namespace }}
---
# Reading the nodes (cluster-wide objects), and the pods bound to them, lets placement count what they hold before
# it makes a pod; nothing more.
apiVersion: rbac.authorization.k8s.io/v1
kind: ClusterRole
metadata:
  name: {{ .Release.Namespace }}-{{ $name }}-nodes
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
rules:
  - apiGroups: [""]
    resources: ["nodes"]
    verbs: ["list"]
  {{- if .Values.orchestrator.countOtherWorkloads }}
  - apiGroups: [""]
    resources: ["pods"]
    verbs: ["list"]
  {{- end }}
---
apiVersion: rbac.authorization.k8s.io/v1
kind: ClusterRoleBinding
metadata:
  name: {{ .Release.Namespace }}-{{ $name }}-nodes
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: ClusterRole
  name: {{ .Release.Namespace }}-{{ $name }}-nodes
subjects:
  - kind: ServiceAccount
    name: {{ $name }}
    namespace: {{ .Release.Namespace }}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
spec:
  # One orchestrator: it holds the registry of devices.
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" . "component" "orchestrator") | nindent 6 }}
  template:
    metadata:
      labels:
        {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 8 }}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: {{ $o.metricsPort | quote }}
        prometheus.io/path: /metrics
        checksum/pipeline: {{ print (include "arcoord.pipelinePod" .) (include "arcoord.globalmapPod" .) | sha256sum }}
    spec:
      serviceAccountName: {{ $name }}
      {{- with (include "arcoord.imagePullSecrets" .) }}
      {{- . | nindent 6 }}
      {{- end }}
      {{- with (include "arcoord.placement" (dict "root" . "tier" $o.tier)) }}
      {{- . | nindent 6 }}
      {{- end }}
      securityContext:
        {{- toYaml .Values.podSecurityContext | nindent 8 }}
      containers:
        - name: orchestrator
          image: {{ include "arcoord.image" (dict "root" . "image" $o.image) | quote }}
          imagePullPolicy: {{ .Values.global.imagePullPolicy }}
          env:
            {{- include "arcoord.commonEnv" . | nindent 12 }}
            - name: ARCOORD_API_PORT
              value: {{ $o.apiPort | quote }}
            - name: ARCOORD_METRICS_PORT
              value: {{ $o.metricsPort | quote }}
            - name: ARCOORD_BACKEND
              value: {{ $o.backend | quote }}
            - name: ARCOORD_MAX_DEVICES
              value: {{ $o.maxDevices | quote }}
            {{- if .Values.bus.tls.enabled }}
            # Each pod it creates gets a router of its own and a certificate per container, from this CA.
            - name: ARCOORD_BUS_PKI_DIR
              value: /run/arcoord/bus-ca
            - name: ARCOORD_BUS_TENANT_ROUTERS
              value: "true"
            {{- end }}
            # The learned selector's model (every device's selector gets it): shipped, a path in the selector image,
            # or empty (forwarding).
            - name: ARCOORD_SELECTOR_MODEL
              value: {{ .Values.pipeline.selector.model | quote }}
            - name: ARCOORD_TOKEN_SECRET
              valueFrom:
                secretKeyRef:
                  name: {{ include "arcoord.secretName" . }}
                  key: token-secret
            - name: ARCOORD_ADMIN_TOKEN
              valueFrom:
                secretKeyRef:
                  name: {{ include "arcoord.secretName" . }}
                  key: admin-token
            {{- include "arcoord.tlsEnv" . | nindent 12 }}
            # What a registered device is told to connect to.
            - name: ARCOORD_GATEWAY_UDP_HOST
              value: {{ $g.publicHost | quote }}
            - name: ARCOORD_GATEWAY_UDP_PORT
              value: {{ $g.udpPort | quote }}
            - name: ARCOORD_GATEWAY_WS_URL
              value: {{ printf "%s://%s:%d/v1/ws" (ternary "wss" $g.wsScheme (not (empty .Values.tls.secretName))) $g.publicHost (int $g.httpPort) | quote }}
            # The kubernetes backend: its namespace, the names of what it creates, and the templates of the pipeline
            # ConfigMap (templates/pipeline.yaml).
            - name: ARCOORD_KUBERNETES__NAMESPACE
              valueFrom:
                fieldRef:
                  fieldPath: metadata.namespace
            - name: ARCOORD_KUBERNETES__NAME_PREFIX
              value: {{ include "arcoord.fullname" . | quote }}
            - name: ARCOORD_KUBERNETES__KIND
              value: {{ .Values.pipeline.tier | quote }}
            - name: ARCOORD_KUBERNETES__POD_TEMPLATE
              value: /etc/arcoord/pipeline/device-pod.yaml
            - name: ARCOORD_KUBERNETES__GLOBALMAP_TEMPLATE
              value: /etc/arcoord/pipeline/globalmap-pod.yaml
            {{- if .Values.globalmap.storage.persistent }}
            - name: ARCOORD_KUBERNETES__GLOBALMAP_CLAIM_TEMPLATE
              value: /etc/arcoord/pipeline/globalmap-pvc.yaml
            {{- end }}
            - name: ARCOORD_KUBERNETES__TIERS
              value: /etc/arcoord/pipeline/tiers.yaml
            {{- if $o.clustersSecret }}
            - name: ARCOORD_KUBERNETES__CLUSTERS
              value: /etc/arcoord/clusters/clusters.yaml
            {{- end }}
          ports:
            - name: api
              containerPort: {{ $o.apiPort }}
              protocol: TCP
            - name: metrics
              containerPort: {{ $o.metricsPort }}
              protocol: TCP
          readinessProbe:
            httpGet:
              path: /healthz
              port: api
              {{- include "arcoord.probeScheme" . | nindent 14 }}
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: api
              {{- include "arcoord.probeScheme" . | nindent 14 }}
            periodSeconds: 10
          securityContext:
            {{- toYaml .Values.containerSecurityContext | nindent 12 }}
          resources:
            {{- toYaml $o.resources | nindent 12 }}
          volumeMounts:
            - name: pipeline
              mountPath: /etc/arcoord/pipeline
              readOnly: true
            {{- if $o.clustersSecret }}
            - name: clusters
              mountPath: /etc/arcoord/clusters
              readOnly: true
            {{- end }}
            {{- include "arcoord.tmpVolumeMount" . | nindent 12 }}
            {{- include "arcoord.tlsVolumeMount" . | nindent 12 }}
            {{- include "arcoord.busVolumeMount" (dict "root" . "volume" "bus") | nindent 12 }}
            {{- if .Values.bus.tls.enabled }}
            - name: bus-ca
              mountPath: /run/arcoord/bus-ca
              readOnly: true
            {{- end }}
      volumes:
        - name: pipeline
          configMap:
            name: {{ include "arcoord.component" (dict "root" . "component" "pipeline") }}
        {{- if $o.clustersSecret }}
        - name: clusters
          secret:
            secretName: {{ $o.clustersSecret }}
            defaultMode: 0440
        {{- end }}
        - name: tmp
          emptyDir: {}
        {{- include "arcoord.tlsVolume" . | nindent 8 }}
        {{- include "arcoord.busVolume" (dict "root" . "role" "orchestrator") | nindent 8 }}
        {{- if .Values.bus.tls.enabled }}
        - name: bus-ca
          secret:
            secretName: {{ include "arcoord.busSecretName" . }}
            defaultMode: 0440
            items:
              - {key: ca.pem, path: ca.pem}
              - {key: ca.key, path: ca.key}
        {{- end }}
---
apiVersion: v1
kind: Service
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
  {{- with $o.service.annotations }}
  annotations:
    {{- toYaml . | nindent 4 }}
  {{- end }}
spec:
  type: {{ $o.service.type }}
  selector:
    {{- include "arcoord.selectorLabels" (dict "root" . "component" "orchestrator") | nindent 4 }}
  ports:
    - name: api
      port: {{ $o.apiPort }}
      targetPort: api
      protocol: TCP
