# irvs on one host: the service, a Zenoh router between it and its clients, and a sim client.
#   mkdir -p models reports && trainer export runs/kitchen-irvs -o models/kitchen.onnx
#   docker compose -f deploy/compose.yaml up --build
# Also run by podman-compose 1.0.3 (Debian 12): see docs/deploy.md, and scripts/image for the images offline.
# $IRVS_MODELS (default ./models) is the service's model repository: NAME.onnx files (version 1 of NAME) and
# NAME/VERSION/model.onnx folders (a new version is served while the service runs: docs/deploy.md). The sim asks
# for model $IRVS_MODEL_NAME (default kitchen).
name: irvs

services:
  router:
    # Keep the router's release in step with the eclipse-zenoh pin in deploy/requirements-service.txt. Where
    # eclipse/zenoh cannot be pulled: ZENOH_ROUTER_IMAGE=irvs-zenoh-router (scripts/image --images router).
    image: ${ZENOH_ROUTER_IMAGE:-eclipse/zenoh}:${ZENOH_VERSION:-1.10.2}
    command: ["-c", "/etc/zenoh/router.json5"]
    init: true
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      # ZENOH_PUBLISH=127.0.0.1:7447 keeps it on this host's loopback.
      - "${ZENOH_PUBLISH:-7447}:7447"
    restart: unless-stopped

  service:
    build:
      context: ..
      dockerfile: Dockerfile
    image: irvs-service:0.1.0
    command: ["--model-repository", "/models", "--model-control-mode", "poll"]
    environment:
      # The service joins the router; clients anywhere reach it through tcp/<host>:7447.
      IRVS_ZENOH_CONNECT: tcp/router:7447
      # Taken from the shell that runs compose when set there, left unset otherwise:
      #   IRVS_API_KEY=... docker compose -f deploy/compose.yaml up
      # With a key, Zenoh peers that connect to the service directly log in as user "irvs" with the key (the
      # image's IRVS_ZENOH_REQUIRE_LOGIN=1); close the router too with a users file and ACL rules (docs/deploy.md).
      IRVS_API_KEY:
    volumes:
      - ${IRVS_MODELS:-../models}:/models:ro
    ports:
      - "${IRVS_PUBLISH:-8000}:8000"
    read_only: true
    # The one writable path: temporary files.
    tmpfs:
      - /tmp
    # The image's HEALTHCHECK probes liveness (/healthz); here healthy means ready (model loaded, warm-up done),
    # so the sim below starts only once actions can be served. Both ask the probes' own port (the image's
    # IRVS_HEALTH_PORT=8001), which no traffic on 8000 can starve; it is not published.
    # CMD-SHELL: podman-compose 1.0.3 quotes the CMD form's words wrongly.
    healthcheck:
      test:
        - CMD-SHELL
        - python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/readyz', timeout=2)"
      interval: 5s
      timeout: 3s
      start_period: 60s
      retries: 3
    stop_grace_period: 40s
    depends_on:
      - router
    restart: unless-stopped

  sim:
    build:
      context: ..
      dockerfile: deploy/sim.Dockerfile
    image: irvs-sim:0.1.0
    # Episodes of the environment the model card records, with actions over Zenoh through the router.
    command:
      - --zenoh
      - tcp/router:7447
      - --model
      - ${IRVS_MODEL_NAME:-kitchen}
      # The card (environment, observation key order, reference scores) comes over Zenoh too: irvs/<name>/model.
      - --episodes
      - "${IRVS_SIM_EPISODES:-10}"
      # Waiting for the card's queryable is the sim's own readiness gate, for engines that start it without
      # waiting for the service's health (podman-compose 1.0.3 ignores the condition below).
      - --wait
      - "180"
      - --out
      - /reports/sim-report.json
    volumes:
      - ${IRVS_REPORTS:-../reports}:/reports
    read_only: true
    tmpfs:
      - /tmp
    depends_on:
      service:
        condition: service_healthy
      router:
        condition: service_started
