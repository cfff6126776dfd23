apiVersion: v2
name: arcoord
description: >-
  arcoord, edge-cloud coordination for multi-user AR: the Zenoh router, the device gateway, a global map per space
  and the orchestrator, which creates each device's pipeline pod (decoder, SLAM engines, selector) from this chart's template.
type: application
version: 0.1.0
appVersion: "0.1.0"
# From 1.20 (API versions and probes chosen by what the cluster serves: gRPC probes from 1.24, the images' health
# check before).
kubeVersion: ">=1.20.0-0"
keywords: [augmented-reality, slam, edge, zenoh]
annotations:
  # The chart and the images it names by default are Apache-2.0 (the vio engine image arcoord/engine-vio too),
  # except the ORB-SLAM3 engine image (arcoord/engine-orbslam3), which contains GPL-3.0 code: see values.yaml,
  # pipeline.engines (each engine's licence).
  artifacthub.io/license: Apache-2.0
