# Valun Bay mission as containers: the same services and command lines as `valun up`
# (services/supervisor.py service_plan with Network.compose and state under /data;
# tests/test_compose.py checks this file against it and against the compose spec).
#
#   docker compose build
#   .venv/bin/valun up --print-env --time-scale 10 > .env   # one mission clock for all (optional)
#   docker compose up
#
# Service names are host names on the compose network: clients reach the router at
# tcp/router:7447 and the sea simulator sends AIS NMEA to gateway:10110/udp. Each
# simulated UAV shares its agent's network namespace, so MAVLink stays on loopback as
# on one machine. In a real deployment leave out the simulators (sea-sim, sim-uav-*):
#   docker compose up router gateway flow-fit gcs detector web uav-agent-1 uav-agent-2

name: valun

x-valun: &valun
  image: valun:latest
  build:
    context: .
    dockerfile: deploy/Dockerfile
  init: true                   # forwards SIGTERM and reaps helpers
  restart: on-failure
  stop_grace_period: 10s       # SIGTERM, then SIGKILL, as `valun up`
  environment:
    VALUN_ZENOH_CONNECT: tcp/router:7447
    VALUN_ZENOH_MODE: client
    VALUN_CLOCK: ${VALUN_CLOCK:-}
    PYTHONUNBUFFERED: "1"
    MAVLINK20: "1"
  volumes:
    - valun-data:/data

services:
  router:
    <<: *valun
    command: ["valun", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

  gateway:
    <<: *valun
    command: ["valun", "gateway", "--scenario", "valun_bay", "--udp", "0.0.0.0:10110", "--log-dir", "/data/gateway/nmea"]
    ports: ["10110:10110/udp"]
    depends_on: [router]

  sea-sim:
    <<: *valun
    command: ["valun", "sea-sim", "--scenario", "valun_bay", "--ais-udp", "gateway:10110"]
    depends_on: [router, gateway]

  flow-fit:
    <<: *valun
    command: ["valun", "flow-fit", "--scenario", "valun_bay", "--state-dir", "/data/flow-fit"]
    depends_on: [router]

  gcs:
    <<: *valun
    command: ["valun", "gcs", "--scenario", "valun_bay", "--mission-id", "1", "--strategy", "hedac", "--state-dir", "/data/gcs"]
    depends_on: [router]

  detector:
    <<: *valun
    command: ["valun", "detector", "serve", "--scenario", "valun_bay"]
    depends_on: [router]

  web:
    <<: *valun
    command: ["valun", "web", "--scenario", "valun_bay", "--mission-id", "1", "--port", "8080", "--state-dir", "/data/web", "--host", "0.0.0.0"]
    ports: ["8080:8080"]
    depends_on: [router]

  uav-agent-1:
    <<: *valun
    command: ["valun", "uav-agent", "--scenario", "valun_bay", "--id", "1", "--mavlink", "udpin:127.0.0.1:14560", "--state-dir", "/data/uav-agent-1"]
    depends_on: [router]

  uav-agent-2:
    <<: *valun
    command: ["valun", "uav-agent", "--scenario", "valun_bay", "--id", "2", "--mavlink", "udpin:127.0.0.1:14570", "--state-dir", "/data/uav-agent-2"]
    depends_on: [router]

  sim-uav-1:
    <<: *valun
    command: ["valun", "sim-uav", "--scenario", "valun_bay", "--id", "1", "--mavlink", "udpout:127.0.0.1:14560", "--image-dir", "/data/sim-uav-1/images"]
    network_mode: "service:uav-agent-1"
    depends_on: [router, uav-agent-1]

  sim-uav-2:
    <<: *valun
    command: ["valun", "sim-uav", "--scenario", "valun_bay", "--id", "2", "--mavlink", "udpout:127.0.0.1:14570", "--image-dir", "/data/sim-uav-2/images"]
    network_mode: "service:uav-agent-2"
    depends_on: [router, uav-agent-2]

volumes:
  valun-data:
