# GORDON: reward server, stub RL workers, Prometheus scraping the server's metrics.
#   docker compose -f docker/compose.yaml up --build
#   WORKERS=8 docker compose -f docker/compose.yaml up --build
# The admin API stays on the container's loopback; to publish it (host loopback only),
# set GORDON_ADMIN_TOKEN and add docker/compose.admin.yaml:
#   GORDON_ADMIN_TOKEN=... docker compose -f docker/compose.yaml -f docker/compose.admin.yaml up --build
name: gordon

services:
  server:
    build:
      context: ..
      dockerfile: docker/server.Dockerfile
    image: gordon-server:local
    environment:
      - GORDON_MODELS_DIR=/models
      - GORDON_LISTEN=0.0.0.0:50051
      - GORDON_METRICS_LISTEN=0.0.0.0:9095
      - GORDON_LOG=${GORDON_LOG:-info}
      # From the calling environment; left unset in the container when unset there.
      - GORDON_ADMIN_TOKEN
    ports:
      - "50051:50051"
      - "9095:9095"
    restart: unless-stopped

  worker:
    build:
      context: ..
      dockerfile: docker/worker.Dockerfile
      args:
        MANISKILL: ${MANISKILL:-0}
    image: gordon-worker:local
    depends_on:
      - server
    deploy:
      replicas: ${WORKERS:-4}
    # The worker waits 10 s for the server's channel; restart covers a slower start.
    restart: on-failure

  prometheus:
    image: prom/prometheus:v3.5.0
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "9090:9090"
    depends_on:
      - server
    restart: unless-stopped
