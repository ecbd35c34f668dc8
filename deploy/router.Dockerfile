# A Zenoh router image made from eclipse-zenoh's Python API (deploy/zenoh/router.py), for compose where the
# eclipse/zenoh image cannot be pulled. Same eclipse-zenoh release as the service (its pin) and the same
# command line as zenohd's for what compose passes (-c FILE). Built by scripts/image --images router:
#   docker build -f deploy/router.Dockerfile -t irvs-zenoh-router:1.10.2 .
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY deploy/wheelhouse/ /wheels/
# 1: install from /wheels alone, with no network inside the build. Unset: the index serves what is missing.
ARG PIP_NO_INDEX
# The service's pins constrain eclipse-zenoh to the service's release.
COPY deploy/requirements-service.txt deploy/
RUN pip install --no-cache-dir --find-links /wheels -c deploy/requirements-service.txt eclipse-zenoh \
    && pip check

FROM ${PYTHON_IMAGE} AS router
LABEL org.opencontainers.image.title="irvs-zenoh-router" \
      org.opencontainers.image.description="A Zenoh router (eclipse-zenoh's Python API in router mode) for irvs-service and its clients" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.vendor="irvs"
RUN groupadd --system --gid 10001 irvs \
    && useradd --uid 10001 --gid irvs --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin irvs
COPY --from=build /opt/venv /opt/venv
COPY deploy/zenoh/router.py /opt/router/router.py
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
USER 10001:10001
EXPOSE 7447/tcp
ENTRYPOINT ["python", "/opt/router/router.py"]
CMD ["-c", "/etc/zenoh/router.json5"]
