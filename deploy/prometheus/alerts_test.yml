# Unit tests of alerts.yml: promtool test rules deploy/prometheus/alerts_test.yml (run by tests/deploy).
rule_files:
  - alerts.yml

evaluation_interval: 1m

tests:
  - interval: 1m
    input_series:
      - series: 'up{job="arcoord-decoder", instance="decoder:9101"}'
        values: '1 1 0 0 0 0'
      - series: 'up{job="arcoord-gateway", instance="gateway:9100"}'
        values: '1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 2m
        alertname: ArcoordServiceDown
        exp_alerts: []
      - eval_time: 4m
        alertname: ArcoordServiceDown
        exp_alerts:
          - exp_labels: {severity: critical, job: arcoord-decoder, instance: "decoder:9101"}
            exp_annotations:
              summary: "arcoord-decoder at decoder:9101 is down"
              description: "Prometheus has not scraped decoder:9101 for a minute: the service is not running or not reachable."

  # phone1 loses 1 frame in 11 (9 %), phone2 1 in 101 (1 %): only phone1 alerts.
  - interval: 1m
    input_series:
      - series: 'arcoord_gateway_frames_lost_total{space="demo", device="phone1"}'
        values: '0+60x15'
      - series: 'arcoord_gateway_frames_reassembled_total{space="demo", device="phone1"}'
        values: '0+600x15'
      - series: 'arcoord_gateway_frames_lost_total{space="demo", device="phone2"}'
        values: '0+6x15'
      - series: 'arcoord_gateway_frames_reassembled_total{space="demo", device="phone2"}'
        values: '0+600x15'
    alert_rule_test:
      - eval_time: 10m
        alertname: ArcoordFramesLost
        exp_alerts:
          - exp_labels: {severity: warning, space: demo, device: phone1}
            exp_annotations:
              summary: "demo/phone1: 9.091% of frames lost"
              description: "More than 5 % of the device's frames arrive incomplete at the gateway (network loss)."

  # Pose latency histograms, 30 poses/s each: phone1 all under 50 ms; phone2 half under 100 ms,
  # all under 250 ms (p95 interpolated to 235 ms).
  - interval: 1m
    input_series:
      - series: 'arcoord_gateway_pose_latency_seconds_bucket{space="demo", device="phone1", le="0.05"}'
        values: '0+1800x15'
      - series: 'arcoord_gateway_pose_latency_seconds_bucket{space="demo", device="phone1", le="0.1"}'
        values: '0+1800x15'
      - series: 'arcoord_gateway_pose_latency_seconds_bucket{space="demo", device="phone1", le="0.25"}'
        values: '0+1800x15'
      - series: 'arcoord_gateway_pose_latency_seconds_bucket{space="demo", device="phone1", le="+Inf"}'
        values: '0+1800x15'
      - series: 'arcoord_gateway_pose_latency_seconds_bucket{space="demo", device="phone2", le="0.05"}'
        values: '0+300x15'
      - series: 'arcoord_gateway_pose_latency_seconds_bucket{space="demo", device="phone2", le="0.1"}'
        values: '0+900x15'
      - series: 'arcoord_gateway_pose_latency_seconds_bucket{space="demo", device="phone2", le="0.25"}'
        values: '0+1800x15'
      - series: 'arcoord_gateway_pose_latency_seconds_bucket{space="demo", device="phone2", le="+Inf"}'
        values: '0+1800x15'
    alert_rule_test:
      - eval_time: 1m
        alertname: ArcoordPoseLatencyHigh
        exp_alerts: []
      - eval_time: 10m
        alertname: ArcoordPoseLatencyHigh
        exp_alerts:
          - exp_labels: {severity: warning, space: demo, device: phone2}
            exp_annotations:
              summary: "demo/phone2: pose latency p95 235ms"
              description: "95 % of poses reach the device later than 100 ms after capture: the AR display lags."

  # An engine that takes one frame in two (30 frames/s in, 15 dropped).
  - interval: 1m
    input_series:
      - series: 'arcoord_engine_frames_received_total{space="demo", device="phone1", engine="orbslam3-mono-inertial"}'
        values: '0+1800x15'
      - series: 'arcoord_engine_frames_dropped_total{space="demo", device="phone1", engine="orbslam3-mono-inertial"}'
        values: '0+900x15'
    alert_rule_test:
      - eval_time: 4m
        alertname: ArcoordEngineFramesDropped
        exp_alerts: []
      - eval_time: 12m
        alertname: ArcoordEngineFramesDropped
        exp_alerts:
          - exp_labels: {severity: warning, space: demo, device: phone1, engine: orbslam3-mono-inertial}
            exp_annotations:
              summary: "orbslam3-mono-inertial of demo/phone1 drops 50% of frames"
              description: "The engine is slower than the camera: more than 20 % of frames are replaced by newer ones before it takes them."

  # Two refusals in the first minutes, then none: the alert fires, then clears once 10 min hold none.
  - interval: 1m
    input_series:
      - series: 'arcoord_orchestrator_placements_total{kind="refused", job="arcoord-orchestrator"}'
        values: '0 1 2 2 2 2 2 2 2 2 2 2 2 2 2 2 2'
      - series: 'arcoord_orchestrator_placements_total{kind="edge", job="arcoord-orchestrator"}'
        values: '0+5x16'
    alert_rule_test:
      - eval_time: 3m
        alertname: ArcoordDevicesRefused
        exp_alerts:
          - exp_labels: {severity: warning, kind: refused, job: arcoord-orchestrator}
            exp_annotations:
              summary: "2 device registrations refused by placement in 10 min"
              description: "No cluster could take them (full, no node that holds the pod, unreachable, or over budget): GET /v1/clusters shows what each holds."
      - eval_time: 16m
        alertname: ArcoordDevicesRefused
        exp_alerts: []

  # The edge cluster's only node cordoned at minute 2; the cloud keeps its nodes.
  - interval: 1m
    input_series:
      - series: 'arcoord_orchestrator_cluster_node_room{cluster="edge-a", resource="nodes"}'
        values: '1 1 0 0 0 0 0 0 0 0'
      - series: 'arcoord_orchestrator_cluster_node_room{cluster="cloud-b", resource="nodes"}'
        values: '3 3 3 3 3 3 3 3 3 3'
    alert_rule_test:
      - eval_time: 4m
        alertname: ArcoordClusterWithoutNodes
        exp_alerts: []
      - eval_time: 8m
        alertname: ArcoordClusterWithoutNodes
        exp_alerts:
          - exp_labels: {severity: critical, cluster: edge-a, resource: nodes}
            exp_annotations:
              summary: "cluster edge-a has no schedulable node of its tier"
              description: "No Ready, uncordoned node matches its tier's selector and tolerations: devices placed there are refused."
