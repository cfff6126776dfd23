# syntax=docker/dockerfile:1
# arcoord globalmap (one per space): holds every device's keyframes and the space's anchors (alignment: later).
#   docker build -f services/globalmap/Dockerfile -t arcoord/globalmap .    (from the repository root)

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM python:3.11-slim-bookworm
LABEL org.opencontainers.image.title="arcoord-globalmap" \
      org.opencontainers.image.description="arcoord global map: the keyframes of every device of a space and its anchors" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
COPY deploy/requirements/base.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/base.txt && rm -rf /tmp/requirements
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
COPY deploy/healthcheck.py /opt/arcoord/healthcheck.py
RUN groupadd --gid 10001 arcoord \
    && useradd --no-log-init --create-home --uid 10001 --gid arcoord --shell /usr/sbin/nologin arcoord
USER 10001:10001
WORKDIR /home/arcoord
# ARCOORD_SPACE is set per space (one global map each); ARCOORD_MAX_KEYFRAMES_PER_MAP bounds each map (2000).
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_GRPC_PORT=7803 \
    ARCOORD_METRICS_PORT=9103 \
    ARCOORD_BUS__MODE=client
EXPOSE 7803/tcp 9103/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "grpc"]
ENTRYPOINT ["python", "-m", "arcoord.globalmap"]
