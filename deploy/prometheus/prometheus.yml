# Prometheus for deploy/compose.yaml: scrapes every drsc replica (DNS service discovery, so
# `docker compose up --scale drsc=N` is picked up) and loads the recording rules beside this file.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - /etc/prometheus/drsc.rules.yml

scrape_configs:
  - job_name: drsc
    metrics_path: /metrics
    dns_sd_configs:
      - names: [drsc]
        type: A
        port: 8080
        refresh_interval: 15s
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
