{{/* API versions picked by the cluster's capabilities, and the selector of every pod of the release. */}}

{{/*
The apiVersion to render a kind in: arcoord.apiVersion (dict "root" $ "kind" "PodDisruptionBudget" "current"
"policy/v1" "older" "policy/v1beta1" "since" "1.21"). A cluster (helm install/upgrade) lists the kinds it serves
("policy/v1/PodDisruptionBudget"): the current version when it serves it, else the older. Offline (helm template,
no --api-versions naming the kind) the list holds group versions only, so the Kubernetes version decides
(--kube-version): the current one from `since` on.
*/}}
{{- define "arcoord.apiVersion" -}}
{{- $versions := .root.Capabilities.APIVersions -}}
{{- if $versions.Has (printf "%s/%s" .current .kind) -}}
{{- .current -}}
{{- else if $versions.Has (printf "%s/%s" .older .kind) -}}
{{- .older -}}
{{- else if semverCompare (printf ">=%s-0" .since) .root.Capabilities.KubeVersion.Version -}}
{{- .current -}}
{{- else -}}
{{- .older -}}
{{- end -}}
{{- end -}}

{{/* policy/v1 is served from Kubernetes 1.21, and policy/v1beta1 PodDisruptionBudgets until 1.24. */}}
{{- define "arcoord.pdbApiVersion" -}}
{{- include "arcoord.apiVersion" (dict "root" . "kind" "PodDisruptionBudget" "current" "policy/v1" "older" "policy/v1beta1" "since" "1.21") -}}
{{- end -}}

{{/* networking.k8s.io/v1 Ingresses are served from Kubernetes 1.19, v1beta1 ones until 1.21. */}}
{{- define "arcoord.ingressApiVersion" -}}
{{- include "arcoord.apiVersion" (dict "root" . "kind" "Ingress" "current" "networking.k8s.io/v1" "older" "networking.k8s.io/v1beta1" "since" "1.19") -}}
{{- end -}}

{{/* Every pod of the release: the static ones and the pipeline pods the orchestrator creates from its template. */}}
{{- define "arcoord.releaseSelectorLabels" -}}
app.kubernetes.io/name: {{ .Chart.Name }}
app.kubernetes.io/instance: {{ .Release.Name }}
{{- end -}}
