# Prometheus for lidar-reloc (docker/compose.yaml): scrapes the service and loads the alert rules.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
rule_files:
  - /etc/prometheus/alerts.yml
scrape_configs:
  - job_name: lidar-reloc
    metrics_path: /metrics
    static_configs:
      - targets: ["lidar-reloc:8000"]
