# syntax=docker/dockerfile:1
# The irvs-service image: `irvs-service` with the service extra only (numpy, ONNX Runtime, FastAPI, uvicorn,
# eclipse-zenoh). No torch, no MuJoCo, no compilers in the final stage.
#   docker build -t irvs-service .
#   docker run -p 8000:8000 -v "$PWD/models:/models" irvs-service --model kitchen.onnx
# The GPU image (ONNX Runtime's CUDA and TensorRT providers, the `gpu` extra in place of onnxruntime; run it with
# `--gpus all` on a host whose NVIDIA driver supports CUDA 13):
#   docker build --build-arg IRVS_DEVICE=gpu -t irvs-service:gpu .
# tests/deploy installs what the build stage installs (its COPY sources and pip commands, read from this file) into
# a fresh virtual environment, checks torch is absent there and serves a real model from it.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
# cpu (default) or gpu: which venv stage the final image takes (BuildKit builds only the one named).
ARG IRVS_DEVICE=cpu

FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# Pinned dependencies in their own layer: rebuilt only when the pins change, not on every source edit.
COPY deploy/requirements-service.txt deploy/
RUN pip install --no-cache-dir -r deploy/requirements-service.txt
# Only service/ is copied, so the wheel holds the service package alone (the pins already satisfy the extra);
# drop the console scripts it declares for the packages left out.
COPY pyproject.toml README.md ./
COPY service/ service/
RUN pip install --no-cache-dir "./[service]" \
    && pip check \
    && rm /opt/venv/bin/trainer /opt/venv/bin/irvs-sim

FROM build AS venv-cpu

# onnxruntime-gpu installs the same `onnxruntime` module as onnxruntime: the CPU build goes first.
FROM build AS venv-gpu
RUN pip uninstall --yes onnxruntime \
    && pip install --no-cache-dir "./[gpu]" \
    && pip check \
    && rm -f /opt/venv/bin/trainer /opt/venv/bin/irvs-sim

# One of the two stages above, not an image to tag (hadolint cannot see through the build argument).
# hadolint ignore=DL3006
FROM venv-${IRVS_DEVICE} AS venv

FROM ${PYTHON_IMAGE} AS service
LABEL org.opencontainers.image.title="irvs-service" \
      org.opencontainers.image.description="Batched tilted Langevin inference for implicit offline RL policies exported to ONNX, over HTTP and Zenoh" \
      org.opencontainers.image.version="0.1.0" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="irvs"
RUN groupadd --system --gid 10001 irvs \
    && useradd --system --uid 10001 --gid irvs --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin irvs
COPY --from=venv /opt/venv /opt/venv
# Inside a container the service must answer on every interface; Zenoh listens for peers and routers on 7447.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    IRVS_HOST=0.0.0.0 \
    IRVS_PORT=8000 \
    IRVS_ZENOH_LISTEN=tcp/0.0.0.0:7447 \
    IRVS_ZENOH_REQUIRE_LOGIN=1
# `--model kitchen.onnx` resolves against the folder mounted here.
WORKDIR /models
USER 10001:10001
EXPOSE 8000/tcp 7447/tcp
# The slim image has no curl; the venv's Python asks /healthz on whatever IRVS_PORT says.
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('IRVS_PORT', '8000') + '/healthz', timeout=2)"]
ENTRYPOINT ["irvs-service"]
