# syntax=docker/dockerfile:1
# arcoord decoder (one per device): H.264 access units to gray frames with their IMU slice and blur metric.
#   docker build -f services/decoder/Dockerfile -t arcoord/decoder .      (from the repository root)

# The shared base (deploy/base.Dockerfile: Python, base.txt, healthcheck.py, user 10001), built first: `make images`
# and compose pass theirs; by hand, tag it as this default (the chart's appVersion).
ARG BASE_IMAGE=arcoord/base:0.1.0

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="arcoord-decoder" \
      org.opencontainers.image.description="arcoord decoder: a device's H.264 video to frames on the Zenoh bus" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
USER 0:0
COPY deploy/requirements/video.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/video.txt && rm -rf /tmp/requirements
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
USER 10001:10001
# ARCOORD_SPACE and ARCOORD_DEVICE name the device served: the orchestrator (or compose) sets them.
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_GRPC_PORT=7801 \
    ARCOORD_METRICS_PORT=9101 \
    ARCOORD_BUS__MODE=client
EXPOSE 7801/tcp 9101/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "grpc"]
ENTRYPOINT ["python", "-m", "arcoord.decoder"]
