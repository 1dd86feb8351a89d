# Overlay that publishes the admin API (LoadModel / ActivateVersion / Rollback / ...) on the
# host's loopback. Refuses to start without a token, so admin is never exposed unguarded:
#   GORDON_ADMIN_TOKEN=$(openssl rand -hex 32) \
#     docker compose -f docker/compose.yaml -f docker/compose.admin.yaml up --build
services:
  server:
    environment:
      - GORDON_ADMIN_LISTEN=0.0.0.0:50052
      - GORDON_ADMIN_TOKEN=${GORDON_ADMIN_TOKEN:?set GORDON_ADMIN_TOKEN to expose the admin API}
    ports:
      - "127.0.0.1:50052:50052"
