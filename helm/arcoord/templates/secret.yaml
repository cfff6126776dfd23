{{- /* The token secret (gateway + orchestrator), the admin API token and the global maps' store key, unless an
existing Secret is named. */ -}}
{{- if not .Values.secrets.existingSecret }}
{{- $name := include "arcoord.secretName" . }}
{{- $previous := (lookup "v1" "Secret" .Release.Namespace $name).data | default dict }}
{{- $token := .Values.secrets.tokenSecret | default (index $previous "token-secret" | default "" | b64dec) | default (randAlphaNum 64) }}
{{- $admin := .Values.secrets.adminToken | default (index $previous "admin-token" | default "" | b64dec) | default (randAlphaNum 48) }}
{{- $store := .Values.secrets.storeKey | default (index $previous "store-key" | default "" | b64dec) | default (randAlphaNum 64) }}
{{- if lt (len $store) 32 }}
{{- fail "secrets.storeKey must be at least 32 characters (the global maps' SQLite encryption key)" }}
{{- end }}
{{- if lt (len $token) 32 }}
{{- fail "secrets.tokenSecret must be at least 32 bytes (HS256 key)" }}
{{- end }}
{{- if lt (len $admin) 32 }}
{{- fail "secrets.adminToken must be at least 32 characters (e.g. openssl rand -hex 32)" }}
{{- end }}
{{- /* The services refuse these at start too (common.settings.check_secret): fail here, not in a crash loop. */ -}}
{{- range $what, $value := dict "tokenSecret" $token "adminToken" $admin }}
{{- if regexMatch "(?i)replace-?me|change-?me|placeholder|openssl-rand" $value }}
{{- fail (printf "secrets.%s is a published placeholder: set one of your own (openssl rand -hex 32) or leave it empty" $what) }}
{{- end }}
{{- end }}
apiVersion: v1
kind: Secret
metadata:
  name: {{ $name }}
  labels:
    {{- include "arcoord.labels" (dict "root" . "component" "secrets") | nindent 4 }}
  annotations:
    # Generated values must survive `helm uninstall` + reinstall only if you want old tokens to stay valid.
    helm.sh/resource-policy: keep
type: Opaque
data:
  token-secret: {{ $token | b64enc | quote }}
  admin-token: {{ $admin | b64enc | quote }}
  store-key: {{ $store | b64enc | quote }}
{{- end }}
