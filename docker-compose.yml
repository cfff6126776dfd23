# arcoord on one machine: the Zenoh router, the gateway, the orchestrator, ONE static device pipeline
# (decoder + two engines, vio and ORB-SLAM3 + selector for the device $ARCOORD_SPACE/$ARCOORD_DEVICE), the global
# map of $ARCOORD_SPACE and Prometheus. Both engines get every frame; the selector runs the learned policy with the
# shipped model over both ($ARCOORD_SELECTOR_MODEL; empty, or a preset no shipped model reads: it forwards vio's
# pose while vio tracks, ORB-SLAM3's otherwise). $ARCOORD_ENGINE picks the ORB-SLAM3 preset (orbslam3-mono-inertial or
# orbslam3-mono) run beside vio.
#
#   cp .env.example .env          # then set the two secrets (and the calibration of your device)
#   docker compose up --build     # first build trains the ORB vocabulary inside the ORB-SLAM3 image (~25 s)
#   docker compose --profile sim up --build    # ... plus the device simulator streaming $ARCOORD_SIM_SEQUENCE
#   docker compose --profile direct up --build # ... plus the experimental direct engine beside the other two
#
# The direct engine (`--profile direct`, the service engine-direct) is experimental and not part of the pipeline:
# it tracks the device's frames and publishes its poses (engine direct) on the bus, to compare with the others,
# and its keyframes (the global map keeps them as engine direct's map), but the selector, the orchestrator's
# static services and the device's registration name vio and ORB-SLAM3 only: its poses never reach the device.
# Without the profile it is neither built nor started.
#
# Why a static pipeline: the orchestrator normally starts a device's services when the device registers (OS
# processes with its local backend, pods on Kubernetes). Inside compose its local backend would have to run
# them inside its own container, which would then need PyAV, gtsam and the GPL ORB-SLAM3 bindings, one container
# holding every device's processes: the opposite of one image per service. So compose starts the pipeline of
# one known device as containers of their own, and the orchestrator runs with the `static` backend: it admits
# only that device, issues its token, and finds its services (already SERVING) at the addresses below instead
# of starting them. More devices means more pipeline blocks (or the Helm chart). A registration must ask for the
# engines this pipeline runs (vio,$ARCOORD_ENGINE; one naming none gets exactly those). Likewise the global map of
# each space is a container of its own (where the local backend starts one per space on demand), found at
# ARCOORD_STATIC_GLOBALMAPS; the orchestrator serves only the spaces named there. The orchestrator's and the global
# map's stores live on named volumes: `docker compose down` keeps them, `down -v` deletes them.
#
# Ports published on the host: 7600/udp + 7601 (gateway: devices), 7700 (orchestrator: registration, admin API),
# 9090 (Prometheus), 7447 on 127.0.0.1 only (Zenoh, for services run by hand). With ARCOORD_TLS_DIR set (see
# .env.example) the gateway's WebSocket is wss:// and the orchestrator's API https://, with the certificate there. Port plan inside the network
# (also the images' defaults, the same as in the Helm chart): decoder gRPC 7801 / metrics 9101, selector
# 7802 / 9102, globalmap 7803 / 9103, engine i of a pipeline 7810+i / 9110+i (here ORB-SLAM3 7810 / 9110 and vio
# 7811 / 9111, and with `--profile direct` the direct engine 7812 / 9112: the three images default to 7810 / 9110,
# so vio and direct are given their own; in the chart's pod vio is engine 2, 7812 / 9112, and direct engine 3,
# 7813 / 9113), gateway metrics 9100, orchestrator metrics 9104. An authenticated bus (mutual TLS and access
# rules): deploy/bus-tls.compose.yml, on top of this file.
#
# Images: each arcoord image builds FROM the shared base arcoord/base (deploy/base.Dockerfile), which the build-only
# service `base` builds; every other build names it (service:base), so compose builds it first, also when the build
# is asked for one service only (`docker compose build gateway`).

name: arcoord

x-bus: &bus
  ARCOORD_BUS__MODE: client
  ARCOORD_BUS__CONNECT: tcp/zenoh:7447
  ARCOORD_LOG_LEVEL: ${ARCOORD_LOG_LEVEL:-INFO}

x-device: &device
  ARCOORD_SPACE: ${ARCOORD_SPACE:-demo}
  ARCOORD_DEVICE: ${ARCOORD_DEVICE:-phone1}

x-grpc-health: &grpc-health
  test: ["CMD", "python", "/opt/arcoord/healthcheck.py", "grpc"]
  interval: 5s
  timeout: 5s
  start_period: 30s
  retries: 5

# TLS at the edges (optional): ARCOORD_TLS_DIR, a folder holding tls.crt (the certificate, for the names devices
# use: ARCOORD_PUBLIC_HOST), tls.key (its key, readable by uid 10001) and ca.crt (what signed it: the simulator
# verifies by it), mounted read-only into the gateway, the orchestrator and the simulator. Unset: both serve plain
# HTTP (./deploy/tls, mounted instead, holds no certificate). Prometheus scrapes their metrics ports, plain HTTP
# on the compose network either way.
x-tls-env: &tls-env
  ARCOORD_TLS_CERT: ${ARCOORD_TLS_DIR:+/run/arcoord/tls/tls.crt}
  ARCOORD_TLS_KEY: ${ARCOORD_TLS_DIR:+/run/arcoord/tls/tls.key}

# The build of every arcoord image: from the repository root, FROM the image of the service `base` (the named context
# arcoord-base, which the Dockerfiles' ARG BASE_IMAGE is set to).
x-build: &build
  context: .
  additional_contexts:
    arcoord-base: service:base
  args:
    BASE_IMAGE: arcoord-base

x-after-zenoh: &after-zenoh
  zenoh:
    condition: service_healthy

services:
  zenoh:
    image: ${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "127.0.0.1:7447:7447/tcp"
    environment:
      RUST_LOG: info
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 5s
      timeout: 3s
      start_period: 5s
      retries: 5
    restart: unless-stopped

  # Build only: the base image of every image below. Its profile is never needed: the builds that name it enable it,
  # and `docker compose up` starts no container of it.
  base:
    profiles: ["base"]
    build:
      context: .
      dockerfile: deploy/base.Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/base:${ARCOORD_TAG:-0.1.0}

  gateway:
    build:
      <<: *build
      dockerfile: services/gateway/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/gateway:${ARCOORD_TAG:-0.1.0}
    environment:
      <<: [*bus, *tls-env]
      ARCOORD_TOKEN_SECRET: ${ARCOORD_TOKEN_SECRET:?set ARCOORD_TOKEN_SECRET in .env (see .env.example)}
      ARCOORD_PUBLIC_HOST: ${ARCOORD_PUBLIC_HOST:-127.0.0.1}
      # 3 refuses device protocol versions 1 and 2 (their datagrams outlive a gateway restart as replays)
      ARCOORD_MIN_PROTOCOL: ${ARCOORD_MIN_PROTOCOL:-3}
      ARCOORD_UDP_PORT: "7600"
      ARCOORD_HTTP_PORT: "7601"
      ARCOORD_METRICS_PORT: "9100"
    volumes:
      - ${ARCOORD_TLS_DIR:-./deploy/tls}:/run/arcoord/tls:ro
    ports:
      - "7600:7600/udp"
      - "7601:7601/tcp"
    depends_on: *after-zenoh
    healthcheck:
      test: ["CMD", "python", "/opt/arcoord/healthcheck.py", "http", "ARCOORD_HTTP_PORT", "/healthz"]
      interval: 5s
      timeout: 5s
      start_period: 20s
      retries: 5
    restart: unless-stopped

  # The static pipeline of $ARCOORD_SPACE/$ARCOORD_DEVICE.
  decoder:
    build:
      <<: *build
      dockerfile: services/decoder/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/decoder:${ARCOORD_TAG:-0.1.0}
    environment:
      <<: [*bus, *device]
      # The camera-IMU time shift of the IMU slices (and the frame size), as the local backend gives it.
      ARCOORD_CALIBRATION: ${ARCOORD_CALIBRATION:?set ARCOORD_CALIBRATION in .env (see .env.example)}
      ARCOORD_GRPC_PORT: "7801"
      ARCOORD_METRICS_PORT: "9101"
    depends_on: *after-zenoh
    healthcheck: *grpc-health
    restart: unless-stopped

  engine-orbslam3:
    build:
      <<: *build
      dockerfile: services/engines/orbslam3/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/engine-orbslam3:${ARCOORD_TAG:-0.1.0}
    environment:
      <<: [*bus, *device]
      ARCOORD_ENGINE: ${ARCOORD_ENGINE:-orbslam3-mono-inertial}
      ARCOORD_CALIBRATION: ${ARCOORD_CALIBRATION:?set ARCOORD_CALIBRATION in .env (see .env.example)}
      ARCOORD_VOCABULARY: /opt/arcoord/orb_vocabulary.txt
      ARCOORD_GRPC_PORT: "7810"
      ARCOORD_METRICS_PORT: "9110"
    depends_on: *after-zenoh
    healthcheck: *grpc-health
    restart: unless-stopped

  # Apache-2.0 (gtsam, OpenCV): no vocabulary, no GPL code.
  engine-vio:
    build:
      <<: *build
      dockerfile: services/engines/vio/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/engine-vio:${ARCOORD_TAG:-0.1.0}
    environment:
      <<: [*bus, *device]
      ARCOORD_ENGINE: vio
      ARCOORD_CALIBRATION: ${ARCOORD_CALIBRATION:?set ARCOORD_CALIBRATION in .env (see .env.example)}
      ARCOORD_GRPC_PORT: "7811"
      ARCOORD_METRICS_PORT: "9111"
    depends_on: *after-zenoh
    healthcheck: *grpc-health
    restart: unless-stopped

  # Optional (`--profile direct`): the experimental direct engine (photometric odometry on inverse-depth keyframes,
  # metric by the IMU), engine 2 of this pipeline. Apache-2.0 (gtsam, OpenCV): no vocabulary, no GPL code. Outside
  # the selection (see the top of this file): nothing waits for it and nothing uses its poses.
  engine-direct:
    profiles: ["direct"]
    build:
      <<: *build
      dockerfile: services/engines/direct/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/engine-direct:${ARCOORD_TAG:-0.1.0}
    environment:
      <<: [*bus, *device]
      ARCOORD_ENGINE: direct
      ARCOORD_CALIBRATION: ${ARCOORD_CALIBRATION:?set ARCOORD_CALIBRATION in .env (see .env.example)}
      ARCOORD_GRPC_PORT: "7812"
      ARCOORD_METRICS_PORT: "9112"
    depends_on: *after-zenoh
    healthcheck: *grpc-health
    restart: unless-stopped

  selector:
    build:
      <<: *build
      dockerfile: services/selector/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/selector:${ARCOORD_TAG:-0.1.0}
    environment:
      <<: [*bus, *device]
      # In order of preference: vio's pose while it tracks, else ORB-SLAM3's.
      ARCOORD_ENGINES: vio,${ARCOORD_ENGINE:-orbslam3-mono-inertial}
      # T_body_cam of the calibration turns the engines' body poses into the camera poses the device gets.
      ARCOORD_CALIBRATION: ${ARCOORD_CALIBRATION:?set ARCOORD_CALIBRATION in .env (see .env.example)}
      # The learned selector: shipped (the default: the image's model over ARCOORD_ENGINES, where one ships; the
      # models are in /opt/arcoord/selector-models) or a model file; empty forwards in the order above.
      ARCOORD_SELECTOR_MODEL: ${ARCOORD_SELECTOR_MODEL-shipped}
      ARCOORD_GRPC_PORT: "7802"
      ARCOORD_METRICS_PORT: "9102"
    depends_on: *after-zenoh
    healthcheck: *grpc-health
    restart: unless-stopped

  # The global map of $ARCOORD_SPACE (one per space: a space more means one more block with its ARCOORD_SPACE, its
  # own volume, and its entry in the orchestrator's ARCOORD_STATIC_GLOBALMAPS). It aligns every device of the space
  # and keeps its anchors, in its store on the volume globalmap-data (encrypted with $ARCOORD_STORE_KEY when set).
  globalmap:
    build:
      <<: *build
      dockerfile: services/globalmap/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/globalmap:${ARCOORD_TAG:-0.1.0}
    environment:
      <<: *bus
      ARCOORD_SPACE: ${ARCOORD_SPACE:-demo}
      ARCOORD_MAX_KEYFRAMES_PER_MAP: "2000"
      ARCOORD_STORE_PATH: /home/arcoord/globalmap.sqlite
      ARCOORD_STORE_KEY: ${ARCOORD_STORE_KEY:-}
      ARCOORD_MAX_ANCHORS: ${ARCOORD_MAX_ANCHORS:-10000}
      ARCOORD_ANCHOR_TTL_S: ${ARCOORD_ANCHOR_TTL_S:-604800}
      ARCOORD_GRPC_PORT: "7803"
      ARCOORD_METRICS_PORT: "9103"
    # The image's home (owned by its user, which a new volume inherits) holds the store.
    volumes:
      - globalmap-data:/home/arcoord
    depends_on: *after-zenoh
    healthcheck: *grpc-health
    restart: unless-stopped

  orchestrator:
    build:
      <<: *build
      dockerfile: services/orchestrator/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/orchestrator:${ARCOORD_TAG:-0.1.0}
    environment:
      <<: [*bus, *tls-env]
      ARCOORD_API_PORT: "7700"
      ARCOORD_METRICS_PORT: "9104"  # plain HTTP for Prometheus, also when the API serves TLS
      ARCOORD_TOKEN_SECRET: ${ARCOORD_TOKEN_SECRET:?set ARCOORD_TOKEN_SECRET in .env (see .env.example)}
      ARCOORD_ADMIN_TOKEN: ${ARCOORD_ADMIN_TOKEN:?set ARCOORD_ADMIN_TOKEN in .env (see .env.example)}
      ARCOORD_GATEWAY_UDP_HOST: ${ARCOORD_PUBLIC_HOST:-127.0.0.1}
      ARCOORD_GATEWAY_UDP_PORT: "7600"
      ARCOORD_GATEWAY_WS_URL: ws${ARCOORD_TLS_DIR:+s}://${ARCOORD_PUBLIC_HOST:-127.0.0.1}:7601/v1/ws
      # The static backend: admits only ARCOORD_STATIC_DEVICE (space/device), whose services already run in the
      # containers above, at ARCOORD_STATIC_SERVICES (service name = host:gRPC port, as in device_plan's names).
      ARCOORD_BACKEND: static
      # A registration naming no engines gets these: the engines the static pipeline runs (an engine list).
      ARCOORD_DEFAULT_ENGINES: vio,${ARCOORD_ENGINE:-orbslam3-mono-inertial}
      ARCOORD_STATIC_DEVICE: ${ARCOORD_SPACE:-demo}/${ARCOORD_DEVICE:-phone1}
      ARCOORD_STATIC_SERVICES: >-
        decoder=decoder:7801,engine:vio=engine-vio:7811,engine:${ARCOORD_ENGINE:-orbslam3-mono-inertial}=engine-orbslam3:7810,selector=selector:7802
      # The global map of each space (space = host:gRPC port): spaces other than these are refused.
      ARCOORD_STATIC_GLOBALMAPS: ${ARCOORD_SPACE:-demo}=globalmap:7803
      # Its own state (the spaces and their quotas) on the volume orchestrator-data; a space created by a
      # registration gets these quotas of anchors (the global map containers apply their own, the same here).
      ARCOORD_DATA_DIR: /home/arcoord/data
      ARCOORD_STORE_KEY: ${ARCOORD_STORE_KEY:-}
      ARCOORD_SPACE_MAX_ANCHORS: ${ARCOORD_MAX_ANCHORS:-10000}
      ARCOORD_ANCHOR_TTL_S: ${ARCOORD_ANCHOR_TTL_S:-604800}
    volumes:
      - orchestrator-data:/home/arcoord
      - ${ARCOORD_TLS_DIR:-./deploy/tls}:/run/arcoord/tls:ro
    ports:
      - "7700:7700/tcp"
    depends_on:
      gateway:
        condition: service_healthy
      globalmap:
        condition: service_healthy
      decoder:
        condition: service_healthy
      engine-orbslam3:
        condition: service_healthy
      engine-vio:
        condition: service_healthy
      selector:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/opt/arcoord/healthcheck.py", "http", "ARCOORD_API_PORT", "/healthz"]
      interval: 5s
      timeout: 5s
      start_period: 20s
      retries: 5
    restart: unless-stopped

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.53.4}
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./deploy/prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
    ports:
      - "9090:9090/tcp"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  # Optional (`--profile sim`): a simulated phone. It uses the host's network so that it reaches the gateway and
  # the orchestrator through their published ports, exactly as a device outside the machine would (Linux hosts).
  device:
    profiles: ["sim"]
    build:
      <<: *build
      dockerfile: services/device/Dockerfile
    image: ${ARCOORD_REGISTRY:-arcoord}/device:${ARCOORD_TAG:-0.1.0}
    network_mode: host
    user: ${ARCOORD_SIM_USER:-10001:10001}
    environment:
      ARCOORD_ADMIN_TOKEN: ${ARCOORD_ADMIN_TOKEN:?set ARCOORD_ADMIN_TOKEN in .env (see .env.example)}  # to register
      ARCOORD_CA_FILE: ${ARCOORD_TLS_DIR:+/run/arcoord/tls/ca.crt}
    command:
      - ${ARCOORD_SIM_SEQUENCE:-/data/walk}
      - --api=http${ARCOORD_TLS_DIR:+s}://127.0.0.1:7700
      - --space=${ARCOORD_SPACE:-demo}
      - --device=${ARCOORD_DEVICE:-phone1}
      - --engines=vio,${ARCOORD_ENGINE:-orbslam3-mono-inertial}
      - --json=/data/sim_${ARCOORD_DEVICE:-phone1}.json
      - --tum=/data/sim_${ARCOORD_DEVICE:-phone1}.txt
    volumes:
      - ./data:/data
      - ${ARCOORD_TLS_DIR:-./deploy/tls}:/run/arcoord/tls:ro
    depends_on:
      orchestrator:
        condition: service_healthy

volumes:
  orchestrator-data:
  globalmap-data:
