# Learner on the CUDA image with one GPU (needs the NVIDIA container toolkit). Compose replaces a list-valued
# `command` whole: this one is the base file's learner command plus --device=cuda (tests/test_deploy.py checks it).
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up --build --scale sim_worker=8
services:
  learner:
    image: saavn:cuda
    build:
      context: ..
      dockerfile: deploy/Dockerfile.cuda
      args:
        BASE_IMAGE: ${SAAVN_BASE_IMAGE:-python:3.11-slim}
        WHEELHOUSE: ${SAAVN_CUDA_WHEELHOUSE:-}
    command:
      - --connect=tcp/router:7447
      - --run-id=${SAAVN_RUN_ID:-compose}
      - --data-root=/data/${SAAVN_PRESET:-tiny}
      - --variant=${SAAVN_VARIANT:-saavn:PVC}
      - --steps=${SAAVN_STEPS:-1000000}
      - --out=/runs/${SAAVN_RUN_ID:-compose}
      - --metrics-port=9101
      - --metrics-addr=0.0.0.0  # as the base file: Prometheus scrapes the learner from its own container
      - --set=dist.ckpt_every=${SAAVN_CKPT_EVERY:-20}
      - --set=dataset=${SAAVN_DATASET:-mp3d}
      - --set=missing_rirs=${SAAVN_MISSING_RIRS:-silence}
      - --expect-workers=${SAAVN_WORKERS:-0}
      - --device=cuda
      - --resume
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
