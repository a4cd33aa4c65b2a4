# syntax=docker/dockerfile:1
# The registration service: the torch-free runtime (onnxruntime, numpy, scipy, no open3d,
# FastAPI, uvicorn) and a model bundle, run as a non-root user on port 8000.
#
# pip installs only from build/container/wheels, downloaded on the host first (builds may not
# reach a package index); scripts/container_smoke.sh does all of it:
#   python3 -m pip download --only-binary=:all: -d build/container/wheels setuptools wheel <dependencies>
#   podman build --format docker -t amr-registration .
# An online build may pass --build-arg PIP_NO_INDEX=0 (the wheels folder must still exist).

ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
ARG PIP_NO_INDEX=1
ENV PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/venv
WORKDIR /src
COPY pyproject.toml README.md container-constraints.txt ./
# The wheel holds all three folders (imported as amr, amr.export and amr.models); export/ is
# code only (nothing the service runs imports torch), models/ the shipped bundles.
COPY service ./service
COPY export ./export
COPY models ./models
# the example pairs the viewer (GET /viewer) offers, package data of amr.examples
COPY examples ./examples
# The core dependencies and the small `las` extra (laspy, lazrs: 3 MB) for LAS/LAZ uploads; not the
# train extra (no torch) nor the e57 one (pye57 brings 60 MB of libE57Format and Xerces).
RUN --mount=type=bind,source=build/container/wheels,target=/wheels \
    /opt/venv/bin/pip install --no-cache-dir --find-links /wheels -c /src/container-constraints.txt "/src[las]"

FROM ${BASE_IMAGE}
# No system libraries: open3d (which loads libGL, libEGL, libusb) is not in the image.
RUN groupadd --gid 10001 amr \
    && useradd --uid 10001 --gid 10001 --no-create-home --shell /usr/sbin/nologin amr
COPY --from=build /opt/venv /opt/venv
ARG BUNDLE_DIR=models/indoor
COPY ${BUNDLE_DIR} /app/models/indoor
# One OpenMP thread per process: concurrency comes from AMR_MAX_CONCURRENCY and --workers.
ENV PATH=/opt/venv/bin:$PATH \
    AMR_BUNDLE=/app/models/indoor \
    OMP_NUM_THREADS=1 \
    PYTHONUNBUFFERED=1
WORKDIR /app
# Numeric, so an orchestrator can verify runAsNonRoot.
USER 10001:10001
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready', timeout=4)"]
CMD ["amr", "serve", "--host", "0.0.0.0", "--port", "8000"]
