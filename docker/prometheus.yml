# Prometheus for docker/compose.yaml: scrapes the GORDON server's metrics endpoint.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: gordon
    metrics_path: /metrics
    static_configs:
      - targets: ["server:9095"]
