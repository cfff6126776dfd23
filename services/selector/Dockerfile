# syntax=docker/dockerfile:1
# arcoord selector (one per device): picks (later fuses) the engines' poses; reads frame_meta and poses, no pixels.
# LICENCE: Apache-2.0; torch (BSD-3-Clause, CPU build) runs the learned selector's error model.
#   docker build -f services/selector/Dockerfile -t arcoord/selector .    (from the repository root)

# The shared base (deploy/base.Dockerfile: Python, base.txt, healthcheck.py, user 10001), built first: `make images`
# and compose pass theirs; by hand, tag it as this default (the chart's appVersion).
ARG BASE_IMAGE=arcoord/base:0.1.0

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY services/ services/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="arcoord-selector" \
      org.opencontainers.image.description="arcoord selector: one continuous pose per device from its engines' poses" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
USER 0:0
COPY deploy/requirements/selector.txt /tmp/requirements/
# torch from PyTorch's CPU index (its +cpu build is preferred over PyPI's CUDA one of the same release)
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu \
        -r /tmp/requirements/selector.txt \
    && rm -rf /tmp/requirements
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps /tmp/wheels/arcoord-*.whl && rm -rf /tmp/wheels
USER 10001:10001
# The trained error models, one per standard engine set (ARCOORD_SELECTOR_MODEL=/opt/arcoord/selector-models).
COPY deploy/selector-models/ /opt/arcoord/selector-models/
# ARCOORD_SPACE, ARCOORD_DEVICE and ARCOORD_ENGINES (engine names to read) are set per device.
ENV ARCOORD_HOST=0.0.0.0 \
    ARCOORD_GRPC_PORT=7802 \
    ARCOORD_METRICS_PORT=9102 \
    ARCOORD_BUS__MODE=client
EXPOSE 7802/tcp 9102/tcp
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/arcoord/healthcheck.py", "grpc"]
ENTRYPOINT ["python", "-m", "arcoord.selector"]
