# syntax=docker/dockerfile:1
# arcoord device simulator: registers at the orchestrator and streams a EuRoC sequence (recorded or rendered by
# `arcoord dataset synth`) to the gateway in real time as a phone would (H.264 + IMU over UDP, WebSocket
# control), then reports the poses it got back and their latency. It carries the renderer (headless EGL + Mesa llvmpipe) and the arcoord CLI, so
# `docker run --entrypoint arcoord arcoord/device dataset synth ...` makes sequences too.
#   docker build -f services/device/Dockerfile -t arcoord/device .        (from the repository root)

# The shared base (deploy/base.Dockerfile: Python, base.txt, healthcheck.py, user 10001), built first: `make images`
# and compose pass theirs; by hand, tag it as this default (the chart's appVersion).
ARG BASE_IMAGE=arcoord/base:0.1.0

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="arcoord-device" \
      org.opencontainers.image.description="arcoord device simulator: streams a sequence like a phone, records its poses" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
USER 0:0
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 \
    && rm -rf /var/lib/apt/lists/*
ENV MPLCONFIGDIR=/tmp/matplotlib
COPY deploy/requirements/api.txt deploy/requirements/video.txt deploy/requirements/synth.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/api.txt -r /tmp/requirements/video.txt \
        -r /tmp/requirements/synth.txt \
    && rm -rf /tmp/requirements
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels \
    && mkdir -p /data && chown 10001:10001 /data
USER 10001:10001
# Sequences in, recorded poses out: mount a host folder here.
WORKDIR /data
# A client only (no server of its own): no HEALTHCHECK.
# python -m arcoord.device.simulator SEQUENCE --api http://ORCHESTRATOR:7700 [--space S --device D --tum out.txt ...]
ENTRYPOINT ["python", "-m", "arcoord.device.simulator"]
CMD ["--help"]
