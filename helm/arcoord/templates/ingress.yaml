{{- /* The orchestrator's device API from outside the cluster (ingress.enabled): registration, admin, /docs. In
networking.k8s.io/v1 where the cluster serves it, else v1beta1 (its backend names serviceName and servicePort). */ -}}
{{- if .Values.ingress.enabled }}
{{- $in := .Values.ingress }}
{{- $apiVersion := include "arcoord.ingressApiVersion" . }}
{{- $service := include "arcoord.component" (dict "root" . "component" "orchestrator") }}
{{- $tls := $in.tls }}
{{- if and (not $tls) .Values.tls.secretName }}
{{- $tls = list (dict "secretName" .Values.tls.secretName "hosts" (compact (list $in.host))) }}
{{- end }}
apiVersion: {{ $apiVersion }}
kind: Ingress
metadata:
  name: {{ $service }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "orchestrator") | nindent 4 }}
  {{- with $in.annotations }}
  annotations:
    {{- toYaml . | nindent 4 }}
  {{- end }}
spec:
  {{- with $in.className }}
  ingressClassName: {{ . }}
  {{- end }}
  {{- with $tls }}
  tls:
    {{- range . }}
    - secretName: {{ .secretName }}
      {{- with .hosts }}
      hosts:
        {{- toYaml . | nindent 8 }}
      {{- end }}
    {{- end }}
  {{- end }}
  rules:
    {{- if $in.host }}
    - host: {{ $in.host | quote }}
      http:
    {{- else }}
    - http:
    {{- end }}
        paths:
          - path: {{ $in.path }}
            pathType: {{ $in.pathType }}
            backend:
              {{- if eq $apiVersion "networking.k8s.io/v1" }}
              service:
                name: {{ $service }}
                port:
                  name: api
              {{- else }}
              serviceName: {{ $service }}
              servicePort: api
              {{- end }}
{{- end }}
