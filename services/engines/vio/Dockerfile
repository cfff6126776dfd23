# syntax=docker/dockerfile:1
# arcoord vio engine (one per device and engine): visual-inertial odometry on gtsam (KLT + IMU
# preintegration + iSAM2 fixed-lag smoother); tracks a device's frames, publishes its metric poses.
#   docker build -f services/engines/vio/Dockerfile -t arcoord/engine-vio .   (from the repository root)
#
# LICENCE: Apache-2.0, the project's own licence, like every arcoord image but the ORB-SLAM3 one. It holds
# no GPL code: gtsam is BSD-licensed, OpenCV Apache-2.0, numpy BSD. No vocabulary is needed.

# The shared base (deploy/base.Dockerfile: Python, base.txt, healthcheck.py, user 10001), built first: `make images`
# and compose pass theirs; by hand, tag it as this default (the chart's appVersion).
ARG BASE_IMAGE=arcoord/base:0.1.0

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${BASE_IMAGE}
USER 0:0
COPY deploy/requirements/video.txt deploy/requirements/vio.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/video.txt -r /tmp/requirements/vio.txt \
    && rm -rf /tmp/requirements
LABEL org.opencontainers.image.title="arcoord-engine-vio" \
      org.opencontainers.image.description="arcoord vio engine (gtsam visual-inertial odometry) on the Zenoh bus" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
USER 10001:10001
# ARCOORD_SPACE, ARCOORD_DEVICE and ARCOORD_CALIBRATION (the device's DeviceCalibration JSON) are set per device.
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_ENGINE=vio \
    ARCOORD_GRPC_PORT=7810 \
    ARCOORD_METRICS_PORT=9110 \
    ARCOORD_BUS__MODE=client
EXPOSE 7810/tcp 9110/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "grpc"]
ENTRYPOINT ["python", "-m", "arcoord.engines"]
