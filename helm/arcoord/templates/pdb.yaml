{{- /* PodDisruptionBudgets of the gateway, the Zenoh router and the orchestrator (podDisruptionBudget). The global
maps (one pod per space, its state on a volume) and the pipeline pods (the orchestrator recreates them) have none. */ -}}
{{- if .Values.podDisruptionBudget.enabled }}
{{- $apiVersion := include "arcoord.pdbApiVersion" . }}
{{- range $component := list "gateway" "zenoh" "orchestrator" }}
{{- $budget := index $.Values.podDisruptionBudget $component }}
---
apiVersion: {{ $apiVersion }}
kind: PodDisruptionBudget
metadata:
  name: {{ include "arcoord.component" (dict "root" $ "component" $component) }}
  labels:
    {{- include "arcoord.labels" (dict "root" $ "component" $component) | nindent 4 }}
spec:
  {{- if not (kindIs "invalid" $budget.minAvailable) }}
  minAvailable: {{ $budget.minAvailable }}
  {{- else }}
  maxUnavailable: {{ $budget.maxUnavailable }}
  {{- end }}
  selector:
    matchLabels:
      {{- include "arcoord.selectorLabels" (dict "root" $ "component" $component) | nindent 6 }}
{{- end }}
{{- end }}
