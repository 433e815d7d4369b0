# etpo on one Docker host: a Zenoh router (the official eclipse/zenoh image), the sensor service,
# the observer service and a Rerun web viewer. Secured by default: TLS on every Zenoh link,
# user/password login and an access-control policy (deploy/zenoh/router-secure.json5).
#
# Before the first `docker compose up` (docs/deploy.md):
#   export ETPO_UID=$(id -u)    # the services read your key files as you
#   etpo dev-ca --plant ${ETPO_PLANT_ID:-plant-1} --config-certs-dir /etc/etpo/certs deploy/certs/dev
#   mkdir -p designs && etpo design examples/academic.toml -o designs/academic.design.toml
#   ETPO_DESIGN=academic.design.toml docker compose up --build
#
# Every setting is an environment variable (or a line in .env); defaults in ${VAR:-default}.
# Published ports listen on 127.0.0.1 only; ETPO_BIND=0.0.0.0 opens them to other hosts.
name: etpo

x-etpo: &etpo
  image: ${ETPO_IMAGE:-etpo:local}
  build:
    context: .
    dockerfile: Dockerfile
  init: true
  user: "${ETPO_UID:-10001}"
  depends_on:
    router:
      condition: service_started
    viewer:
      condition: service_started
      required: false
  volumes:
    - type: bind
      source: ${ETPO_DESIGN_DIR:-./designs}
      target: /etc/etpo/designs
      read_only: true
    - type: bind
      source: ${ETPO_CERTS_DIR:-./deploy/certs/dev}
      target: /etc/etpo/certs
      read_only: true
    - type: bind
      source: ${ETPO_RUNS_DIR:-./runs}
      target: /var/lib/etpo
  environment:
    RUST_LOG: ${ETPO_RUST_LOG:-warn}

services:
  router:
    # Pinned to the zenoh-python version in pyproject.toml (the protocol must match).
    image: eclipse/zenoh:${ETPO_ZENOH_VERSION:-1.10.2}
    restart: unless-stopped
    command: ["-c", "/etc/etpo/certs/zenoh/${ETPO_ROUTER_CONFIG:-router-secure.json5}"]
    environment:
      RUST_LOG: ${ETPO_RUST_LOG:-warn}
    volumes:
      - type: bind
        source: ${ETPO_CERTS_DIR:-./deploy/certs/dev}
        target: /etc/etpo/certs
        read_only: true
    ports:
      - "${ETPO_BIND:-127.0.0.1}:${ETPO_ROUTER_PORT:-7447}:7447/tcp"

  sensor:
    <<: *etpo
    restart: "no"
    command: >-
      sensor /etc/etpo/designs/${ETPO_DESIGN:-design.toml}
      --run-id ${ETPO_RUN_ID:-compose}
      --plant-id ${ETPO_PLANT_ID:-plant-1}
      --policy ${ETPO_POLICY:-event}
      --speed ${ETPO_SPEED:-1}
      --summary /var/lib/etpo/sensor-summary.json
      --mode client
      --cfg /etc/etpo/certs/zenoh/${ETPO_SENSOR_CONFIG:-sensor-secure.json5}
      --connect ${ETPO_ROUTER_ENDPOINT:-tls/router:7447}
      ${ETPO_SENSOR_ARGS:-}
      --rerun ${ETPO_RERUN:-connect rerun+http://viewer:9876/proxy}

  observer:
    <<: *etpo
    restart: unless-stopped
    command: >-
      observer /etc/etpo/designs/${ETPO_DESIGN:-design.toml}
      --run-id ${ETPO_RUN_ID:-compose}
      --plant-id ${ETPO_PLANT_ID:-plant-1}
      --summary /var/lib/etpo/observer-summary.json
      --mode client
      --cfg /etc/etpo/certs/zenoh/${ETPO_OBSERVER_CONFIG:-observer-secure.json5}
      --connect ${ETPO_ROUTER_ENDPOINT:-tls/router:7447}
      ${ETPO_OBSERVER_ARGS:-}
      --rerun ${ETPO_RERUN:-connect rerun+http://viewer:9876/proxy}

  viewer:
    image: ${ETPO_IMAGE:-etpo:local}
    build:
      context: .
      dockerfile: Dockerfile
    init: true
    restart: unless-stopped
    entrypoint: ["rerun-viewer"]
    # gRPC on 9876 (the services log there), the web viewer on 9090: open
    # http://127.0.0.1:9090/?url=rerun%2Bhttp://127.0.0.1:9876/proxy
    command: ["--serve-web", "--bind", "0.0.0.0", "--port", "9876", "--web-viewer-port", "9090", "--hide-welcome-screen"]
    ports:
      - "${ETPO_BIND:-127.0.0.1}:${ETPO_VIEWER_GRPC_PORT:-9876}:9876/tcp"
      - "${ETPO_BIND:-127.0.0.1}:${ETPO_VIEWER_WEB_PORT:-9090}:9090/tcp"
