# syntax=docker/dockerfile:1
# arcoord gateway (shared, scaled horizontally): terminates the devices' UDP video + IMU and WebSocket control,
# publishes on the bus, sends each device its own poses back.
#   docker build -f services/gateway/Dockerfile -t arcoord/gateway .      (from the repository root)

# The shared base (deploy/base.Dockerfile: Python, base.txt, healthcheck.py, user 10001), built first: `make images`
# and compose pass theirs; by hand, tag it as this default (the chart's appVersion).
ARG BASE_IMAGE=arcoord/base:0.1.0

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="arcoord-gateway" \
      org.opencontainers.image.description="arcoord gateway: device connections (UDP + WebSocket) to the Zenoh bus" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
USER 0:0
COPY deploy/requirements/api.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/api.txt && rm -rf /tmp/requirements
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
USER 10001:10001
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_UDP_PORT=7600 \
    ARCOORD_HTTP_PORT=7601 \
    ARCOORD_METRICS_PORT=9100 \
    ARCOORD_BUS__MODE=client
EXPOSE 7600/udp 7601/tcp 9100/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "http", "ARCOORD_HTTP_PORT", "/healthz"]
ENTRYPOINT ["python", "-m", "arcoord.gateway"]
