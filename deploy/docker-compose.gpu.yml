# GPU overlay: one NVIDIA GPU per worker, CUDA build of torch. Needs the NVIDIA driver and the NVIDIA
# container toolkit on the host.
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml build   # one image
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up
#
# DEPLOY_TORCH_CUDA_INDEX_URL selects the CUDA wheels (default cu126); pick one your driver supports.
# With `--scale fsd=N` every replica asks for one GPU (count: 1); on a multi-GPU host pin replicas to
# devices with `device_ids` in per-replica services instead, or DEPLOY_GPU_DEVICE=cuda:K.
# The worker's device is DEPLOY_GPU_DEVICE (default cuda), not FSD_DEVICE, so a deploy/.env made from
# env.example for the CPU file cannot turn the GPU worker back to cpu. replay and monitor run the same
# (CUDA) image as the worker: one build.

x-fsd-gpu-build: &fsd-gpu-build
  context: ..
  dockerfile: deploy/Dockerfile
  args:
    TORCH_VERSION: ${DEPLOY_TORCH_VERSION:-2.13.0}
    TORCH_INDEX_URL: ${DEPLOY_TORCH_CUDA_INDEX_URL:-https://download.pytorch.org/whl/cu126}

services:
  fsd:
    build: *fsd-gpu-build
    image: ${DEPLOY_FSD_GPU_IMAGE:-fsd-service:cuda}
    environment:
      # Its own variable, never FSD_DEVICE: env.example (copied to deploy/.env) is for the CPU base file,
      # and a FSD_DEVICE=cpu there must not quietly run the CUDA image on the CPU.
      FSD_DEVICE: ${DEPLOY_GPU_DEVICE:-cuda}
      FSD_CHECKPOINT: ${FSD_CHECKPOINT:-cpu}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
  # One image for the whole deployment: the tools run the CUDA image too (on the CPU, like in the base).
  replay:
    image: ${DEPLOY_FSD_GPU_IMAGE:-fsd-service:cuda}
  monitor:
    image: ${DEPLOY_FSD_GPU_IMAGE:-fsd-service:cuda}
