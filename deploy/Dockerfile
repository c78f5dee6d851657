# CPU image for every saavn service (router, sim_worker, learner, evaluator).
#   docker build -f deploy/Dockerfile -t saavn:cpu .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# The CPU build of torch first, from PyTorch's CPU wheel index, so nothing later pulls a CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# Dependencies as their own layer: editing the sources does not reinstall them.
COPY pyproject.toml README.md ./
RUN mkdir -p saavn_common services && touch saavn_common/__init__.py services/__init__.py \
 && pip install . && pip uninstall -y saavn

COPY saavn_common ./saavn_common
COPY services ./services
RUN pip install --no-deps . && useradd --create-home --uid 1000 saavn && mkdir -p /data /runs \
 && chown saavn /data /runs
USER saavn

# 7447 zenoh (router), 9100-9103 Prometheus metrics (router, learner, sim_worker, evaluator)
EXPOSE 7447 9100 9101 9102 9103
ENTRYPOINT ["saavn"]
CMD ["--help"]
