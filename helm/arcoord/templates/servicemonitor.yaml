{{- /* A Prometheus Operator ServiceMonitor (serviceMonitor.enabled) for the gateway's and the orchestrator's metrics,
and a ClusterIP Service of each one's metrics port for it to find the pods by: their own Services carry only what
devices and admins reach. Both metrics ports serve plain HTTP, also with tls.secretName. */ -}}
{{- if .Values.serviceMonitor.enabled }}
{{- $sm := .Values.serviceMonitor }}
{{- range $component, $port := dict "gateway" $.Values.gateway.metricsPort "orchestrator" $.Values.orchestrator.metricsPort }}
---
apiVersion: v1
kind: Service
metadata:
  name: {{ include "arcoord.component" (dict "root" $ "component" (printf "%s-metrics" $component)) }}
  labels:
    {{- include "arcoord.labels" (dict "root" $ "component" $component) | nindent 4 }}
    arcoord.io/metrics: "true"
spec:
  type: ClusterIP
  selector:
    {{- include "arcoord.selectorLabels" (dict "root" $ "component" $component) | nindent 4 }}
  ports:
    - name: metrics
      port: {{ $port }}
      targetPort: metrics
      protocol: TCP
{{- end }}
---
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: {{ include "arcoord.fullname" . }}
  namespace: {{ $sm.namespace | default .Release.Namespace }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "metrics") | nindent 4 }}
    {{- with $sm.labels }}
    {{- toYaml . | nindent 4 }}
    {{- end }}
spec:
  namespaceSelector:
    matchNames: [{{ .Release.Namespace | quote }}]
  selector:
    matchLabels:
      {{- include "arcoord.releaseSelectorLabels" . | nindent 6 }}
      arcoord.io/metrics: "true"
  # The component (gateway, orchestrator) as a label of every series.
  targetLabels: [app.kubernetes.io/component]
  endpoints:
    - port: metrics
      path: /metrics
      scheme: http
      interval: {{ $sm.interval }}
      {{- with $sm.scrapeTimeout }}
      scrapeTimeout: {{ . }}
      {{- end }}
{{- end }}
