# The MMT pipeline in containers: remote site -> link -> operator, meshes from the tessellation
# service (any number of replicas behind haproxy), the web viewer on the host's loopback.
#
#   MMT_UID=$(id -u) MMT_GID=$(id -g) docker-compose up --scale tessellation=3
#   (or: docker compose up ...)   then open http://127.0.0.1:8080 while the operator runs
#
# Every service runs `mmt container NAME`, configured by MMT_* environment variables
# (mmt/demo/settings.py; README "The demo"). The operator (headless, sim hand, no real-time
# scheduling) runs MMT_OPERATOR_DURATION seconds, then writes session.mmtrec, summary.json and
# plots/ to ${MMT_RUNS_DIR:-./runs}/compose and exits. Containers run as MMT_UID:MMT_GID
# (default 1000, the image's user `mmt`) so that the bind-mounted runs folder is writable.
x-mmt: &mmt
  image: mmt-testbed:local
  build: {context: ., network: host}
  init: true                      # signals reach mmt; zombies are reaped
  user: "${MMT_UID:-1000}:${MMT_GID:-1000}"
  stop_signal: SIGINT             # every mmt command stops cleanly on Ctrl-C
  stop_grace_period: 20s

x-health: &health                 # docker/health.py: plain pyzmq / urllib, no project imports
  interval: 10s
  timeout: 30s
  retries: 3
  start_period: 600s              # first start on a slow machine: site contact meshes

services:
  remote-site:
    <<: *mmt
    command: ["mmt", "container", "remote-site"]
    environment:
      MMT_SITE_SEED: ${MMT_SITE_SEED:-0}
      MMT_SITE_PUBLISH_TRUTH_HZ: ${MMT_SITE_PUBLISH_TRUTH_HZ:-10}
    healthcheck:
      <<: *health
      test: ["CMD", "python", "/app/docker/health.py", "snapshot", "5560"]

  tessellation:                   # scale it: --scale tessellation=3 (no fixed host port)
    <<: *mmt
    command: ["mmt", "container", "tessellation"]
    environment:
      MMT_API_TOKEN: ${MMT_API_TOKEN:-}
      MMT_TESSELLATION_WORKERS: ${MMT_TESSELLATION_WORKERS:-1}
    healthcheck:
      <<: *health
      test: ["CMD", "python", "/app/docker/health.py", "http", "8000", "/healthz"]

  tessellation-lb:                # Debian's haproxy: round robin over every replica
    <<: *mmt
    command: ["haproxy", "-db", "-f", "/app/docker/haproxy.cfg"]
    stop_signal: SIGTERM
    depends_on:
      tessellation: {condition: service_healthy}
    ports:
      - "127.0.0.1:${MMT_TESSELLATION_HOST_PORT:-8000}:8000"   # the host's loopback only
    healthcheck:
      <<: *health
      start_period: 30s
      test: ["CMD", "python", "/app/docker/health.py", "http", "8000", "/healthz"]

  link:
    <<: *mmt
    command: ["mmt", "container", "link"]
    environment:
      MMT_LINK_PROFILE: ${MMT_LINK_PROFILE:-intercontinental}
      MMT_LINK_SITE: tcp://remote-site:5560
    depends_on:
      remote-site: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: ["CMD", "python", "/app/docker/health.py", "snapshot", "5570"]

  operator:
    <<: *mmt
    command: ["mmt", "container", "operator"]
    environment:
      MMT_API_TOKEN: ${MMT_API_TOKEN:-}
      MMT_OPERATOR_REMOTE: tcp://link:5570
      MMT_OPERATOR_SITE_TRUTH: tcp://remote-site:5561
      MMT_OPERATOR_TESSELLATOR: http://tessellation-lb:8000
      MMT_OPERATOR_DURATION: ${MMT_OPERATOR_DURATION:-30}
      MMT_OPERATOR_OUT: /app/runs/compose
      MMT_OPERATOR_NICE: ${MMT_OPERATOR_NICE:--10}
    cap_add: [SYS_NICE]           # for the nice value only: containers get no SCHED_FIFO here
    depends_on:
      link: {condition: service_healthy}
      tessellation-lb: {condition: service_healthy}
    volumes:
      - ${MMT_RUNS_DIR:-./runs}:/app/runs
    restart: "no"

  viewer:
    <<: *mmt
    command: ["mmt", "container", "viewer"]
    environment:
      MMT_VIEWER_TELEMETRY: tcp://operator:5590
    depends_on:
      operator: {condition: service_started}
    ports:
      - "127.0.0.1:${MMT_VIEWER_HOST_PORT:-8080}:8080"   # the web viewer, host loopback only
    healthcheck:
      <<: *health
      start_period: 60s
      test: ["CMD", "python", "/app/docker/health.py", "http", "8080", "/"]
