# The testbed's processes on one machine. Untested here (no Docker engine on the
# development machines); every command below is the same `mmt` command the README runs.
#
#   docker compose up tessellation          # the HTTP tessellation service on 127.0.0.1:8000
#   docker compose run --rm operator-demo   # the sim-device demo, meshes fetched from it
#
# The remote site (ZeroMQ) and the link emulator come with their own issues.
services:
  tessellation:
    build: .
    command: mmt serve tessellation --host 0.0.0.0 --port 8000 --workers 2 --cache-mb 512
    ports:
      - "127.0.0.1:8000:8000"        # published on the host's loopback only
    environment:
      MMT_API_TOKEN: ${MMT_API_TOKEN:-}
    healthcheck:
      test: ["CMD", "python", "-c", "import sys,urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3).status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s
    stop_signal: SIGTERM
    stop_grace_period: 20s
    restart: unless-stopped

  operator-demo:
    build: .
    # containers get no real-time scheduling by default: --no-realtime
    command: mmt operator --device sim --scene scenes/demo.yaml --tessellator http://tessellation:8000 --no-realtime --out /app/runs/demo
    depends_on:
      tessellation:
        condition: service_healthy
    volumes:
      - ./runs:/app/runs
    profiles: ["demo"]
