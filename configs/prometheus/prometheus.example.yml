# Example Prometheus configuration for gearwatch.
#
# Install beside the rules: copy this file to /etc/prometheus/prometheus.yml (or
# merge its parts into yours) and gearwatch.rules.yml next to it; `rule_files`
# paths are resolved relative to this file. Check with
#   promtool check config /etc/prometheus/prometheus.yml
# See docs/deployment.md, "Wiring Prometheus".

global:
  # One sample per 15 s is plenty: the server exports counters for every
  # revolution, so nothing between two scrapes is lost, and the rules' windows
  # (5m, 10m) hold 20-40 samples.
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - gearwatch.rules.yml

alerting:
  alertmanagers:
    - static_configs:
        - targets: ["127.0.0.1:9093"]

scrape_configs:
  - job_name: gearwatch # the rules and dashboards select on this name
    metrics_path: /metrics
    static_configs:
      # One entry per gearwatch server. `site` and `plant` become labels of every
      # series of that server, and so of every alert: the asset label says which
      # gearbox, these say where it is.
      - targets: ["127.0.0.1:9109"]
        labels:
          site: lyon
          plant: press-line-2
