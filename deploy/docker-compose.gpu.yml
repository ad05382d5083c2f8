# GPU overlay: one NVIDIA GPU per worker, CUDA build of torch. Needs the NVIDIA driver and the NVIDIA
# container toolkit on the host.
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up --build
#
# DEPLOY_TORCH_CUDA_INDEX_URL selects the CUDA wheels (default cu126); pick one your driver supports.
# With `--scale fsd=N` every replica asks for one GPU (count: 1); on a multi-GPU host pin replicas to
# devices with `device_ids` in per-replica services instead, or FSD_DEVICE=cuda:K.
# replay and monitor keep the CPU image of the base file.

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
      FSD_DEVICE: ${FSD_DEVICE:-cuda}
      FSD_CHECKPOINT: ${FSD_CHECKPOINT:-cpu}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
