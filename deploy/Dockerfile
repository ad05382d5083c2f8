# syntax=docker/dockerfile:1
# FSD detection worker image. Build from the repository root:
#
#   docker build -f deploy/Dockerfile -t fsd-service:latest .                       # CPU (default)
#   docker build -f deploy/Dockerfile -t fsd-service:cuda \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu126 .       # CUDA (see below)
#
# CPU: torch comes from the official CPU wheel index (no CUDA libraries, ~10x smaller image).
# CUDA: the CUDA wheels of torch bundle the CUDA runtime, cuDNN and NCCL as pip packages, so the same slim
# Python base works; the host only needs the NVIDIA driver and the NVIDIA container toolkit
# (`docker run --gpus all`, or deploy/docker-compose.gpu.yml). Pick the cuXYZ index your driver supports.
# BASE_IMAGE may be swapped for an nvidia/cuda runtime image that has Python 3.11 if you prefer system CUDA.
#
# The entry point is `fsd-service` with `run` as the default command, so `docker run IMAGE` starts the
# worker and `docker run IMAGE publish ...` / `echo` / `health` run the tools from the same image.

ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, in its own layer: it is by far the largest and changes least often.
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md /src/
COPY fsd /src/fsd
COPY schemas /src/schemas
COPY service /src/service
# A regular (non-editable) install: the package, the JSON Schemas and the shipped weights
# (fsd/weights/*.pt, package data) end up in site-packages.
RUN pip install /src \
    && python -c "import importlib.resources as r, fsd; w = r.files('fsd') / 'weights' / 'cpu.pt'; \
assert w.is_file(), f'shipped weights missing: {w}'; print('weights', w)"

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="fsd-service" \
      org.opencontainers.image.description="Fully Sparse 3D Object Detection (FSD) served on Eclipse Zenoh" \
      org.opencontainers.image.licenses="Apache-2.0"
COPY --from=build /opt/venv /opt/venv
RUN groupadd --system --gid 10001 fsd \
    && useradd --system --uid 10001 --gid fsd --home-dir /home/fsd --create-home --shell /usr/sbin/nologin fsd
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OMP_NUM_THREADS=4
USER 10001:10001
WORKDIR /home/fsd
# zenoh is a client of a router in this image's deployments; no port is listened on by default.
# --this-host: the check asks only this container's own worker (a hung replica fails it).
HEALTHCHECK --interval=15s --timeout=10s --start-period=120s --retries=3 CMD ["fsd-service", "health", "--this-host"]
ENTRYPOINT ["fsd-service"]
CMD ["run"]
