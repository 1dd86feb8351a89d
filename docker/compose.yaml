# GORDON: reward server, stub RL workers, Prometheus scraping the server's metrics.
#   docker compose -f docker/compose.yaml up --build
#   WORKERS=8 docker compose -f docker/compose.yaml up --build
# Several reward-server replicas behind the one name `server` (each worker resolves it to
# every replica's address and keeps each episode on one of them, see
# gordon_client.replicas; Prometheus finds them by the same name):
#   docker compose -f docker/compose.yaml up --build --scale server=2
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
    # A host port per replica, from these ranges (up to 4 replicas published).
    ports:
      - "50051-50054:50051"
      - "9095-9098:9095"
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
    # Resolves `server` once, when it starts, to every replica (a replica that dies is
    # dropped, its episodes moved); a worker started before any replica restarts on failure.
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
