# syntax=docker/dockerfile:1
# arcoord ORB-SLAM3 engine (one per device and engine): tracks a device's frames, publishes its poses.
#   docker build -f services/engines/orbslam3/Dockerfile -t arcoord/engine-orbslam3 .   (from the repository root)
#
# LICENCE: this image contains ORB-SLAM3 through pyorbslam3, which is GPL-3.0 (its wheel declares
# GPL-3.0-only; ORB-SLAM3's sources are GPL-3.0-or-later), so the image as a whole is distributed under the
# GPL-3.0. It is the only arcoord image with GPL code: nothing else installs deploy/requirements/orbslam3.txt.
#
# ORB vocabulary: none can be downloaded, so the `vocabulary` stage trains one at build time from views the
# project's renderer makes (`arcoord vocab build --rendered 240`, ~25 s on two cores; headless OpenGL with
# Mesa's llvmpipe, which only that stage installs). The runtime stage keeps just the file, at
# /opt/arcoord/orb_vocabulary.txt (ARCOORD_VOCABULARY). To use another vocabulary, mount it over that path
# (or elsewhere and point ARCOORD_VOCABULARY at it); VOCAB_VIEWS=N changes how many views are rendered.

# The shared base (deploy/base.Dockerfile: Python, base.txt, healthcheck.py, user 10001), built first: `make images`
# and compose pass theirs; by hand, tag it as this default (the chart's appVersion).
ARG BASE_IMAGE=arcoord/base:0.1.0

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

# What the engine needs at run time: the GL/X11 client libraries pyorbslam3's extension links (ORB-SLAM3's
# Pangolin viewer is never opened), and the Python packages.
FROM ${BASE_IMAGE} AS runtime-deps
USER 0:0
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libopengl0 libegl1 libsm6 libice6 libx11-6 libxext6 \
    && rm -rf /var/lib/apt/lists/*
COPY deploy/requirements/video.txt deploy/requirements/orbslam3.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/video.txt -r /tmp/requirements/orbslam3.txt \
    && rm -rf /tmp/requirements
USER 10001:10001

# Build stage only: train the ORB vocabulary (EGL + Mesa llvmpipe for the renderer, the CLI's packages).
FROM runtime-deps AS vocabulary
# Root to its end (DL3002): no container runs this stage, the image takes only its vocabulary file.
# hadolint ignore=DL3002
USER 0:0
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl-mesa0 libgl1-mesa-dri libgbm1 \
    && rm -rf /var/lib/apt/lists/*
COPY deploy/requirements/synth.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/synth.txt && rm -rf /tmp/requirements
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
ARG VOCAB_VIEWS=240
RUN mkdir -p /opt/arcoord \
    && arcoord vocab build --rendered "${VOCAB_VIEWS}" --out /opt/arcoord/orb_vocabulary.txt

FROM runtime-deps
LABEL org.opencontainers.image.title="arcoord-engine-orbslam3" \
      org.opencontainers.image.description="arcoord ORB-SLAM3 engine (mono / mono-inertial) on the Zenoh bus" \
      org.opencontainers.image.licenses="GPL-3.0-only" \
      org.opencontainers.image.vendor="arcoord"
USER 0:0
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
USER 10001:10001
COPY --from=vocabulary /opt/arcoord/orb_vocabulary.txt /opt/arcoord/orb_vocabulary.txt
# ARCOORD_SPACE, ARCOORD_DEVICE and ARCOORD_CALIBRATION (the device's DeviceCalibration JSON) are set per device.
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_ENGINE=orbslam3-mono-inertial \
    ARCOORD_VOCABULARY=/opt/arcoord/orb_vocabulary.txt \
    ARCOORD_GRPC_PORT=7810 \
    ARCOORD_METRICS_PORT=9110 \
    ARCOORD_BUS__MODE=client
EXPOSE 7810/tcp 9110/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "grpc"]
ENTRYPOINT ["python", "-m", "arcoord.engines"]
