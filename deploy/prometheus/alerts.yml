# Alert rules of an arcoord deployment (compose: prometheus.yml loads this file; Kubernetes: kubernetes.yml).
# Unit tests: alerts_test.yml (`promtool test rules deploy/prometheus/alerts_test.yml`).
groups:
  - name: arcoord-availability
    rules:
      - alert: ArcoordServiceDown
        expr: up{job=~"arcoord-.*"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.job }} at {{ $labels.instance }} is down"
          description: "Prometheus has not scraped {{ $labels.instance }} for a minute: the service is not running or not reachable."

      - alert: ArcoordDeviceServiceExited
        expr: increase(arcoord_orchestrator_service_exits_total[5m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.service }} of {{ $labels.space }}/{{ $labels.device }} ended on its own"
          description: "A per-device service exited without being stopped; the device is degraded."

  - name: arcoord-realtime
    rules:
      # Capture to pose back: the display budget of handheld AR is about three frames (100 ms), which 99 % of
      # poses must meet (DESIGN.md); alert on the 95th percentile over five minutes.
      - alert: ArcoordPoseLatencyHigh
        expr: |
          histogram_quantile(0.95,
            sum by (le, space, device) (rate(arcoord_gateway_pose_latency_seconds_bucket[5m]))
          ) > 0.100
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.space }}/{{ $labels.device }}: pose latency p95 {{ $value | humanizeDuration }}"
          description: "95 % of poses reach the device later than 100 ms after capture: the AR display lags."

      - alert: ArcoordFramesLost
        expr: |
          sum by (space, device) (rate(arcoord_gateway_frames_lost_total[5m]))
            /
          (
            sum by (space, device) (rate(arcoord_gateway_frames_lost_total[5m]))
            + sum by (space, device) (rate(arcoord_gateway_frames_reassembled_total[5m]))
          ) > 0.05
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.space }}/{{ $labels.device }}: {{ $value | humanizePercentage }} of frames lost"
          description: "More than 5 % of the device's frames arrive incomplete at the gateway (network loss)."

      - alert: ArcoordEngineFramesDropped
        expr: |
          sum by (space, device, engine) (rate(arcoord_engine_frames_dropped_total[5m]))
            /
          sum by (space, device, engine) (rate(arcoord_engine_frames_received_total[5m])) > 0.20
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.engine }} of {{ $labels.space }}/{{ $labels.device }} drops {{ $value | humanizePercentage }} of frames"
          description: "The engine is slower than the camera: more than 20 % of frames are replaced by newer ones before it takes them."

      - alert: ArcoordEngineSlow
        expr: |
          histogram_quantile(0.95,
            sum by (le, space, device, engine) (rate(arcoord_engine_track_ms_bucket[5m]))
          ) > 50
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.engine }} of {{ $labels.space }}/{{ $labels.device }}: tracking p95 {{ $value }} ms"
          description: "The engine's 95th percentile per frame exceeds 50 ms (budget: 15 ms for the fastest engine, ORB-SLAM3 p95 about 53 ms)."

      - alert: ArcoordCorruptVideo
        expr: sum by (space, device) (rate(arcoord_decoder_corrupt_total[5m])) > 0.1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.space }}/{{ $labels.device }}: corrupt access units"
          description: "More than one corrupt access unit every 10 s: each one costs frames until the next IDR."

  - name: arcoord-capacity
    rules:
      # The kubernetes backend: registrations answered 503 for want of room, and clusters whose tier has no node
      # that takes pods (every device placed there would be refused).
      - alert: ArcoordDevicesRefused
        expr: increase(arcoord_orchestrator_placements_total{kind="refused"}[10m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanize }} device registrations refused by placement in 10 min"
          description: "No cluster could take them (full, no node that holds the pod, unreachable, or over budget): GET /v1/clusters shows what each holds."

      - alert: ArcoordClusterWithoutNodes
        expr: arcoord_orchestrator_cluster_node_room{resource="nodes"} == 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "cluster {{ $labels.cluster }} has no schedulable node of its tier"
          description: "No Ready, uncordoned node matches its tier's selector and tolerations: devices placed there are refused."

  - name: arcoord-security
    rules:
      - alert: ArcoordDatagramsRejected
        expr: sum by (reason) (rate(arcoord_gateway_datagrams_rejected_total{reason=~"bad_mac|replayed|unknown_session"}[5m])) > 1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "gateway rejects {{ $value }} datagrams/s ({{ $labels.reason }})"
          description: "Sustained datagrams with a bad MAC, replayed or for unknown sessions: a misbehaving client or an attack."
