# Grafana data source for the gearwatch dashboards.
#
# Copy to /etc/grafana/provisioning/datasources/gearwatch.yml and set `url` to
# your Prometheus. The dashboards reference this data source by its fixed uid,
# so keep `uid` as it is (rename `name` freely). See docs/deployment.md,
# "Wiring Grafana".
apiVersion: 1

datasources:
  - name: gearwatch Prometheus
    uid: gearwatch-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: false
    editable: false
    jsonData:
      # Prometheus' scrape interval, so $__rate_interval and step choices fit it.
      timeInterval: 15s
      httpMethod: POST
