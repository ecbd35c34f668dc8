# The irvs-service image: `irvs-service` with the service extra only (numpy, ONNX Runtime, FastAPI, uvicorn,
# eclipse-zenoh). No torch, no MuJoCo, no compilers in the final stage. One file for Docker (BuildKit or the
# legacy builder) and buildah/podman: no build argument names a stage, and only documented syntax (no `# syntax=`
# line: BuildKit's built-in frontend reads it, with no frontend image to pull).
#   docker build -t irvs-service .
#   docker run -p 8000:8000 -v "$PWD/models:/models:ro" --read-only --tmpfs /tmp irvs-service --model kitchen.onnx
# Offline (no package index, no registry): scripts/image fills deploy/wheelhouse/, makes a Debian base and builds
# with --build-arg PIP_NO_INDEX=1 --build-arg PYTHON_IMAGE=<that base>.
# The GPU image (ONNX Runtime's CUDA and TensorRT providers, the `gpu` extra in place of onnxruntime; run it with
# `--gpus all` on a host whose NVIDIA driver supports CUDA 13):
#   docker build --build-arg IRVS_DEVICE=gpu -t irvs-service:gpu .
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# Wheels placed here (scripts/image) are preferred by pip; in the repository the folder holds only its README.
COPY deploy/wheelhouse/ /wheels/
# 1 (or true): install from /wheels alone, with no network inside the build. Unset: the index serves what is missing.
ARG PIP_NO_INDEX
# Pinned dependencies in their own layer: rebuilt only when the pins change, not on every source edit.
COPY deploy/requirements-service.txt deploy/
RUN pip install --no-cache-dir --find-links /wheels -r deploy/requirements-service.txt
# Only service/ is copied, so the wheel holds the service package alone (the pins already satisfy the extra);
# drop the console scripts it declares for the packages left out.
COPY pyproject.toml README.md ./
COPY service/ service/
RUN pip install --no-cache-dir --find-links /wheels "./[service]" \
    && pip check \
    && rm /opt/venv/bin/trainer /opt/venv/bin/irvs-sim
# cpu (default) or gpu. A build argument read here, not a stage chosen by one: buildah cannot expand an argument
# in FROM, and Docker's legacy builder runs every stage ahead of the target, so a GPU stage would be built (and
# its CUDA wheels fetched) for every CPU image. onnxruntime-gpu installs the same `onnxruntime` module as
# onnxruntime: the CPU build goes first.
ARG IRVS_DEVICE=cpu
RUN if [ "$IRVS_DEVICE" = gpu ]; then \
        pip uninstall --yes onnxruntime \
        && pip install --no-cache-dir --find-links /wheels "./[gpu]" \
        && pip check; \
    elif [ "$IRVS_DEVICE" != cpu ]; then \
        echo "IRVS_DEVICE is cpu or gpu, not '$IRVS_DEVICE'" >&2 && exit 2; \
    fi

FROM ${PYTHON_IMAGE} AS service
LABEL org.opencontainers.image.title="irvs-service" \
      org.opencontainers.image.description="Batched tilted Langevin inference for implicit offline RL policies exported to ONNX, over HTTP and Zenoh" \
      org.opencontainers.image.version="0.1.0" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="irvs"
RUN groupadd --system --gid 10001 irvs \
    && useradd --uid 10001 --gid irvs --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin irvs
COPY --from=build /opt/venv /opt/venv
# Inside a container the service must answer on every interface; Zenoh listens for peers and routers on 7447.
# Nothing is written at run time but temporary files: run with --read-only and a tmpfs on /tmp (TMPDIR).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    TMPDIR=/tmp \
    IRVS_HOST=0.0.0.0 \
    IRVS_PORT=8000 \
    IRVS_HEALTH_PORT=8001 \
    IRVS_ZENOH_LISTEN=tcp/0.0.0.0:7447 \
    IRVS_ZENOH_REQUIRE_LOGIN=1
# `--model kitchen.onnx` resolves against the folder mounted here.
WORKDIR /models
USER 10001:10001
EXPOSE 8000/tcp 8001/tcp 7447/tcp
# Neither base has curl; the venv's Python asks /healthz on the probes' own port (IRVS_HEALTH_PORT: no flood on
# the main port delays it), else on IRVS_PORT.
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + (os.environ.get('IRVS_HEALTH_PORT') or os.environ.get('IRVS_PORT', '8000')) + '/healthz', timeout=2)"]
# SIGTERM drains (docs/deploy.md): give the container a stop timeout above --drain-timeout-s (30 s).
STOPSIGNAL SIGTERM
ENTRYPOINT ["irvs-service"]
