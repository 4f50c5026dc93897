# Grafana dashboard provider for gearwatch: the JSON files are the source of truth.
#
# Copy to /etc/grafana/provisioning/dashboards/gearwatch.yml and the files of
# configs/grafana/dashboards/ to the folder named in `options.path`. Grafana
# reloads them when they change; edits made in the UI cannot be saved over them
# (change the JSON and commit instead). See docs/deployment.md, "Wiring Grafana".
apiVersion: 1

providers:
  - name: gearwatch
    orgId: 1
    folder: gearwatch
    folderUid: gearwatch
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/gearwatch
      foldersFromFilesStructure: false
