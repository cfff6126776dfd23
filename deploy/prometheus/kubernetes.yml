# Prometheus scrape jobs for the Helm chart's pods (add them to your Prometheus; rules: alerts.yml).
# The chart annotates every arcoord pod with prometheus.io/scrape: "true". Single-container pods (gateway,
# orchestrator, globalmap) also say which port (prometheus.io/port) and path; a device's pipeline pod has one container
# per service (decoder, engines, selector), so instead each container names its metrics port "metrics-...".
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: arcoord-pods
    kubernetes_sd_configs:
      - role: pod
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_part_of, __meta_kubernetes_pod_annotation_prometheus_io_scrape]
        regex: arcoord;true
        action: keep
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_port]
        regex: ""
        action: drop
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        regex: '([^:]+)(?::\d+)?;(\d+)'
        replacement: '$1:$2'
        target_label: __address__
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_path]
        regex: (.+)
        target_label: __metrics_path__
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_component]
        target_label: service
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod

  - job_name: arcoord-pipelines
    kubernetes_sd_configs:
      - role: pod
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_part_of, __meta_kubernetes_pod_annotation_prometheus_io_scrape]
        regex: arcoord;true
        action: keep
      - source_labels: [__meta_kubernetes_pod_container_port_name]
        regex: metrics-.+
        action: keep
      - source_labels: [__meta_kubernetes_pod_container_name]
        target_label: service
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod
