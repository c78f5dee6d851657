# CPU image for every saavn service (router, sim_worker, learner, evaluator).
#   docker build -f deploy/Dockerfile -t saavn:cpu .
#
# Online (the default): the official python:3.11-slim base, torch 2.13.0 from PyTorch's CPU wheel index, the rest
# from PyPI. Offline (no registry of images or packages reachable), both from local copies:
#   BASE_IMAGE  any image with python3 + venv, e.g. a Debian root file system loaded with `docker import`
#   WHEELHOUSE  a directory inside the build context holding every wheel, made on a connected host with
#               `pip download -d deploy/wheels torch==2.13.0 setuptools wheel .`
#   docker build -f deploy/Dockerfile --build-arg BASE_IMAGE=saavn-base:bookworm \
#                --build-arg WHEELHOUSE=deploy/wheels -t saavn:cpu .
# (docs/deploy.md, "Offline build"). Works with the classic builder and BuildKit alike.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS deps
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
ARG WHEELHOUSE=
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# The wheelhouse (or, online, a placeholder file so that COPY always has a source).
COPY ${WHEELHOUSE:-deploy/Dockerfile} /wheelhouse/
# The dependencies' venv, copied whole into the runtime stage; offline, pip reads the wheelhouse only (a config
# file of the build stages, empty online).
RUN python3 -m venv /opt/saavn \
 && if [ -n "$WHEELHOUSE" ]; then printf '[global]\nno-index = true\nfind-links = /wheelhouse\n'; fi > /etc/pip-build.conf
ENV PATH=/opt/saavn/bin:$PATH PIP_CONFIG_FILE=/etc/pip-build.conf
WORKDIR /src

# The CPU build of torch first, so nothing later pulls a CUDA build.
RUN if [ -n "$WHEELHOUSE" ]; then pip install torch==2.13.0; else pip install torch==2.13.0 --index-url "$TORCH_INDEX"; fi

# Dependencies as their own layer: editing the sources does not reinstall them.
COPY pyproject.toml README.md ./
RUN mkdir -p saavn_common services && touch saavn_common/__init__.py services/__init__.py \
 && pip install . && pip uninstall -y saavn

# The project itself in a prefix of its own: editing the sources rebuilds only this small layer, not the venv's.
FROM deps AS app
COPY saavn_common ./saavn_common
COPY services ./services
RUN pip install --no-deps --target /opt/saavn-app .

FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 VIRTUAL_ENV=/opt/saavn \
    PYTHONPATH=/opt/saavn-app PATH=/opt/saavn-app/bin:/opt/saavn/bin:$PATH
COPY --from=deps /opt/saavn /opt/saavn
COPY --from=app /opt/saavn-app /opt/saavn-app
# Non-root; /data, /runs and /certs owned by it, so named volumes mounted there start with that owner.
RUN useradd --create-home --uid 1000 saavn && mkdir -p /data /runs /certs && chown saavn:saavn /data /runs /certs \
    && chmod 700 /certs
USER saavn
WORKDIR /home/saavn

# 7447 zenoh (router), 9100-9103 Prometheus metrics (router, learner, sim_worker, evaluator)
EXPOSE 7447 9100 9101 9102 9103
ENTRYPOINT ["saavn"]
CMD ["--help"]
