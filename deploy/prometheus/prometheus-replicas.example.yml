# Prometheus for gearwatch server replicas behind HAProxy (docs/scale-out.md):
# configs/prometheus/prometheus.example.yml with the static target replaced by
# the file_sd list of replicas. Files are resolved relative to this file:
# install it as /etc/prometheus/prometheus.yml beside gearwatch.rules.yml and
# gearwatch-replicas.yml, then `promtool check config /etc/prometheus/prometheus.yml`.

global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - gearwatch.rules.yml

alerting:
  alertmanagers:
    - static_configs:
        - targets: ["127.0.0.1:9093"]

scrape_configs:
  # One job for every replica: the rules select `job="gearwatch"`.
  - job_name: gearwatch
    file_sd_configs:
      - files: [gearwatch-replicas.yml]
