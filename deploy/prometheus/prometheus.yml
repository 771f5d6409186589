# Prometheus for the docker-compose deployment: scrapes every SpbTrack service's metrics endpoint on the compose
# network (the services bind 0.0.0.0 inside their containers; no metrics port is published on the host).
# The ports here are the metrics ports set in docker-compose.yml (SPB_*__METRICS__PORT).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

# Alerting rules (relative to this file).
rule_files:
  - alerts.yml

scrape_configs:
  - job_name: ingestor
    static_configs:
      - targets: ["ingestor:9101"]
        labels: {service: ingestor}

  # Detector workers are scaled (deploy.replicas): the compose DNS name resolves to every replica.
  - job_name: detector
    dns_sd_configs:
      - names: ["detector"]
        type: A
        port: 9102
    relabel_configs:
      - target_label: service
        replacement: detector

  - job_name: tracker
    static_configs:
      - targets: ["tracker:9103"]
        labels: {service: tracker}

  - job_name: counting
    static_configs:
      - targets: ["counting:9104"]
        labels: {service: counting}

  - job_name: dashboard
    static_configs:
      - targets: ["dashboard:9105"]
        labels: {service: dashboard}

  - job_name: mqtt
    static_configs:
      - targets: ["mqtt:9106"]
        labels: {service: mqtt}
