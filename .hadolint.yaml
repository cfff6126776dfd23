# hadolint settings for every Dockerfile of the repository (tests/deploy/test_dockerfiles.py runs hadolint with
# this file and fails on any finding, infos included).
failure-threshold: info

ignored:
  # DL3008 (pin apt package versions): the base image tag python:3.11-slim-bookworm pins the Debian release.
  # Debian replaces package versions on point and security releases and drops the old ones from its mirrors,
  # so exact apt pins would break builds after the next security update without making them reproducible.
  # Python packages, where pins stay installable, are pinned exactly (deploy/requirements/*.txt).
  - DL3008

# Only Docker Hub's official images (python) are pulled by the Dockerfiles.
trustedRegistries:
  - docker.io

# Every image states its licence (SPDX) and its name; other labels are allowed.
label-schema:
  org.opencontainers.image.licenses: spdx
  org.opencontainers.image.title: text
strict-labels: false
