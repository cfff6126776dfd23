{{- /* The bus's CA and the certificates of the chart's own bus roles (the shared router, the gateway, the orchestrator),
generated once and kept across upgrades, unless bus.tls.existingSecret names a Secret of them. The tenants'
certificates are the orchestrator's to issue, per pod. */ -}}
{{- if and .Values.bus.tls.enabled (not .Values.bus.tls.existingSecret) }}
{{- $name := include "arcoord.busSecretName" . }}
{{- $previous := (lookup "v1" "Secret" .Release.Namespace $name).data | default dict }}
{{- $data := dict }}
{{- if hasKey $previous "ca.key" }}
{{- $data = $previous }}
{{- else }}
{{- $ca := genCA "arcoord bus CA" 3650 }}
{{- $router := include "arcoord.component" (dict "root" . "component" "zenoh") }}
{{- $ns := .Release.Namespace }}
{{- /* its Service's names (the tenants' routers check them), and loopback for the router's own health check */ -}}
{{- $routerNames := list $router (printf "%s.%s" $router $ns) (printf "%s.%s.svc" $router $ns) (printf "%s.%s.svc.cluster.local" $router $ns) "localhost" }}
{{- $_ := set $data "ca.pem" ($ca.Cert | b64enc) }}
{{- $_ := set $data "ca.key" ($ca.Key | b64enc) }}
{{- range $role, $names := dict "router" $routerNames "gateway" (list "localhost") "orchestrator" (list "localhost") }}
{{- $cert := genSignedCert $role (list "127.0.0.1") $names 3650 $ca }}
{{- $_ := set $data (printf "%s.pem" $role) ($cert.Cert | b64enc) }}
{{- $_ := set $data (printf "%s.key" $role) ($cert.Key | b64enc) }}
{{- end }}
{{- end }}
apiVersion: v1
kind: Secret
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "bus") | nindent 4 }}
  annotations:
    # Kept by `helm uninstall`, as the token secret is: the tenants' Secrets of running pods are of this CA.
    helm.sh/resource-policy: keep
type: Opaque
data:
  {{- range $key := keys $data | sortAlpha }}
  {{ $key }}: {{ index $data $key | quote }}
  {{- end }}
{{- end }}
