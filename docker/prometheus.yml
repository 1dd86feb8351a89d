# Prometheus for docker/compose.yaml: scrapes the GORDON server's metrics endpoint.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: gordon
    metrics_path: /metrics
    # Every replica of the compose service `server` (docker compose --scale server=N).
    dns_sd_configs:
      - names: ["server"]
        type: A
        port: 9095
