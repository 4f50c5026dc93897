# Prometheus file_sd targets: the gearwatch server replicas, one metrics
# address each (deploy/replicas/N.env, GEARWATCH_METRICS_LISTEN). Install as
# /etc/prometheus/gearwatch-replicas.yml; Prometheus rereads it on change, so
# adding a replica needs no reload.
#
# Every replica carries the same target labels: the rules and dashboards
# aggregate over `instance` (the address, set by Prometheus) to follow an
# asset from replica to replica, and expect nothing else to differ. `replica`
# names the replica in the server panels and is aggregated away like
# `instance` (configs/prometheus/gearwatch.rules.yml).
- targets: ["127.0.0.1:9111"]
  labels:
    site: lyon
    plant: press-line-2
    replica: "1"
- targets: ["127.0.0.1:9112"]
  labels:
    site: lyon
    plant: press-line-2
    replica: "2"
