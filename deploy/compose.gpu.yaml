# The CUDA image on an NVIDIA GPU (needs the NVIDIA Container Toolkit):
#   docker compose -f deploy/compose.yaml -f deploy/compose.gpu.yaml up --build
services:
  drsc:
    image: ${DRSC_IMAGE:-drsc:cuda}
    build:
      context: ..
      dockerfile: deploy/Dockerfile.cuda
    environment:
      DRSC_DEVICE: cuda
      DRSC_WORKERS: ${DRSC_WORKERS:-1}
      DRSC_MAX_BATCH: ${DRSC_MAX_BATCH:-8}
    healthcheck:
      start_period: 120s
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
