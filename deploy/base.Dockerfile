# syntax=docker/dockerfile:1
# arcoord/base: what every arcoord image shares, built before the others by `make images` and by compose (its
# build-only service `base`): Python 3.11 on Debian 12, the bus/control/settings/metrics requirements
# (deploy/requirements/base.txt), the health check and the unprivileged user 10001 the chart runs every container as.
# It ends as that user: an image built on it (FROM ${BASE_IMAGE}) switches to root for its own installs (USER 0:0 ...
# USER 10001:10001; numeric, as hadolint's DL3066 wants).
#   docker build -f deploy/base.Dockerfile -t arcoord/base:0.1.0 .   (from the repository root; the images'
#   BASE_IMAGE defaults to this tag, the chart's appVersion)

FROM python:3.11-slim-bookworm
LABEL org.opencontainers.image.title="arcoord-base" \
      org.opencontainers.image.description="arcoord base: Python 3.11, the requirements every arcoord image shares, user 10001" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="arcoord"
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
COPY deploy/requirements/base.txt /tmp/requirements/
RUN pip install --no-cache-dir -r /tmp/requirements/base.txt \
    && rm -rf /tmp/requirements
COPY deploy/healthcheck.py /opt/arcoord/healthcheck.py
RUN groupadd --gid 10001 arcoord \
    && useradd --no-log-init --create-home --uid 10001 --gid arcoord --shell /usr/sbin/nologin arcoord
USER 10001:10001
WORKDIR /home/arcoord
