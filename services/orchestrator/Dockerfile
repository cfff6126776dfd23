# syntax=docker/dockerfile:1
# arcoord orchestrator: REST admin API (registration, tokens, placement) and gRPC control of per-device services.
#   docker build -f services/orchestrator/Dockerfile -t arcoord/orchestrator .   (from the repository root)
# This image runs no per-device service itself (it has neither PyAV nor ORB-SLAM3): in compose the device
# pipeline runs in its own containers, on Kubernetes the orchestrator creates pods from the chart's template.

# The shared base (deploy/base.Dockerfile: Python, base.txt, healthcheck.py, user 10001), built first: `make images`
# and compose pass theirs; by hand, tag it as this default (the chart's appVersion).
ARG BASE_IMAGE=arcoord/base:0.1.0

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="arcoord-orchestrator" \
      org.opencontainers.image.description="arcoord orchestrator: admits devices and places their services" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
USER 0:0
COPY deploy/requirements/api.txt deploy/requirements/kubernetes.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/api.txt -r /tmp/requirements/kubernetes.txt \
    && rm -rf /tmp/requirements
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
USER 10001:10001
# The API port also serves /metrics and /healthz.
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_API_PORT=7700 \
    ARCOORD_BUS__MODE=client
EXPOSE 7700/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "http", "ARCOORD_API_PORT", "/healthz"]
ENTRYPOINT ["python", "-m", "arcoord.orchestrator"]
