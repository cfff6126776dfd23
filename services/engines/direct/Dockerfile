# syntax=docker/dockerfile:1
# arcoord direct engine (one per device and engine; experimental): photometric odometry on inverse-depth
# keyframes (numpy + OpenCV, the inner loops compiled by numba), made metric by the IMU (gtsam preintegration,
# through arcoord.engines.vio.imu); tracks a device's frames, publishes its poses (metric once the IMU gives the scale).
#   docker build -f services/engines/direct/Dockerfile -t arcoord/engine-direct .   (from the repository root)
#
# LICENCE: Apache-2.0, the project's own licence, like every arcoord image but the ORB-SLAM3 one. It holds
# no GPL code: gtsam is BSD-licensed, OpenCV Apache-2.0, numpy BSD, numba and llvmlite BSD-2-Clause (LLVM itself
# Apache-2.0 with the LLVM exception). No vocabulary is needed.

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
COPY deploy/requirements/video.txt deploy/requirements/vio.txt deploy/requirements/direct.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/video.txt -r /tmp/requirements/vio.txt \
        -r /tmp/requirements/direct.txt \
    && rm -rf /tmp/requirements
LABEL org.opencontainers.image.title="arcoord-engine-direct" \
      org.opencontainers.image.description="arcoord direct engine (experimental: photometric odometry, IMU-scaled) on the Zenoh bus" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
USER 10001:10001
# ARCOORD_SPACE, ARCOORD_DEVICE and ARCOORD_CALIBRATION (the device's DeviceCalibration JSON) are set per device.
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_ENGINE=direct \
    ARCOORD_GRPC_PORT=7810 \
    ARCOORD_METRICS_PORT=9110 \
    ARCOORD_BUS__MODE=client \
    NUMBA_CACHE_DIR=/tmp/numba-cache
# numba's compiled kernels are cached under /tmp: the only writable path with a read-only root filesystem (chart)
EXPOSE 7810/tcp 9110/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "grpc"]
ENTRYPOINT ["python", "-m", "arcoord.engines"]
