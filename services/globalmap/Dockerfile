# syntax=docker/dockerfile:1
# arcoord globalmap (one per space): places every device of the space in one frame, keeps the space's anchors.
#   docker build -f services/globalmap/Dockerfile -t arcoord/globalmap .    (from the repository root)
#
# ORB vocabulary (place recognition's bag of words): none can be downloaded, so the `vocabulary` stage trains one
# at build time from views the project's renderer makes, as the orbslam3 image's does; the runtime stage keeps
# just the file, at /opt/arcoord/orb_vocabulary.txt (ARCOORD_VOCABULARY). State: ARCOORD_STORE_PATH on a volume.

# The shared base (deploy/base.Dockerfile: Python, base.txt, healthcheck.py, user 10001), built first: `make images`
# and compose pass theirs; by hand, tag it as this default (the chart's appVersion).
ARG BASE_IMAGE=arcoord/base:0.1.0

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${BASE_IMAGE} AS runtime-deps
USER 0:0
COPY deploy/requirements/video.txt deploy/requirements/vio.txt deploy/requirements/globalmap.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/video.txt -r /tmp/requirements/vio.txt \
        -r /tmp/requirements/globalmap.txt \
    && rm -rf /tmp/requirements
USER 10001:10001

# Build stage only: train the ORB vocabulary (EGL + Mesa llvmpipe for the renderer, the CLI's packages).
FROM runtime-deps AS vocabulary
# Root to its end (DL3002): no container runs this stage, the image takes only its vocabulary file.
# hadolint ignore=DL3002
USER 0:0
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 \
    && rm -rf /var/lib/apt/lists/*
COPY deploy/requirements/synth.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/synth.txt && rm -rf /tmp/requirements
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
ARG VOCAB_VIEWS=240
RUN mkdir -p /opt/arcoord \
    && arcoord vocab build --rendered "${VOCAB_VIEWS}" --out /opt/arcoord/orb_vocabulary.txt

FROM runtime-deps
LABEL org.opencontainers.image.title="arcoord-globalmap" \
      org.opencontainers.image.description="arcoord global map: every device of a space in one frame, and its anchors" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
USER 0:0
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
USER 10001:10001
COPY --from=vocabulary /opt/arcoord/orb_vocabulary.txt /opt/arcoord/orb_vocabulary.txt
# ARCOORD_SPACE is set per space (one global map each); ARCOORD_MAX_KEYFRAMES_PER_MAP bounds each map (2000).
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_VOCABULARY=/opt/arcoord/orb_vocabulary.txt \
    ARCOORD_GRPC_PORT=7803 \
    ARCOORD_METRICS_PORT=9103 \
    ARCOORD_BUS__MODE=client
EXPOSE 7803/tcp 9103/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "grpc"]
ENTRYPOINT ["python", "-m", "arcoord.globalmap"]
