# The irvs-sim client image: the sim extra (gymnasium, gymnasium-robotics, MuJoCo, httpx, eclipse-zenoh) and the
# package's own environments (clients/envs, torch-free). No torch, no ONNX Runtime. Built by deploy/compose.yaml,
# or offline by scripts/image --images sim (the wheelhouse and base as for the Dockerfile at the root):
#   docker build -f deploy/sim.Dockerfile -t irvs-sim .
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# Wheels placed here (scripts/image) are preferred by pip; in the repository the folder holds only its README.
COPY deploy/wheelhouse/ /wheels/
# 1: install from /wheels alone, with no network inside the build. Unset: the index serves what is missing.
ARG PIP_NO_INDEX
COPY deploy/requirements-sim.txt deploy/
RUN pip install --no-cache-dir --find-links /wheels -r deploy/requirements-sim.txt
COPY pyproject.toml README.md ./
COPY service/ service/
COPY clients/ clients/
# The wheel carries the service and the clients but not the trainer: drop the commands this image cannot run.
RUN pip install --no-cache-dir --find-links /wheels "./[sim]" \
    && pip check \
    && rm /opt/venv/bin/trainer /opt/venv/bin/irvs-service

FROM ${PYTHON_IMAGE} AS sim
LABEL org.opencontainers.image.title="irvs-sim" \
      org.opencontainers.image.description="Runs gymnasium and MuJoCo episodes with actions from irvs-service over HTTP or Zenoh" \
      org.opencontainers.image.version="0.1.0" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="irvs"
RUN groupadd --system --gid 10001 irvs \
    && useradd --uid 10001 --gid irvs --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin irvs \
    && mkdir /reports \
    && chown irvs:irvs /reports
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=disable
# The JSON report (--out, default sim-report.json, never over an earlier one) lands here; mount a folder to keep it.
WORKDIR /reports
USER 10001:10001
ENTRYPOINT ["irvs-sim"]
