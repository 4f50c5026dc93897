# Example Alertmanager configuration for gearwatch alerts.
#
# severity="page" (GearToothFault) goes to the on-call receiver at once and is
# repeated every 4 hours until resolved; severity="warning" (the monitoring
# itself is impaired) goes to the maintenance team's queue. Replace the two
# webhook URLs by your receivers (email, chat, pager...). Check with
#   amtool check-config alertmanager.example.yml
# See docs/deployment.md, "Wiring Alertmanager".

route:
  receiver: maintenance
  group_by: [alertname, site, plant, asset]
  group_wait: 30s
  group_interval: 5m
  repeat_interval: 12h
  routes:
    - matchers: ['severity="page"']
      receiver: on-call
      group_wait: 10s
      repeat_interval: 4h

inhibit_rules:
  # A silent agent explains an asset whose learning does not progress. The
  # asset alerts carry no `instance` (they follow an asset from server replica
  # to replica), so `equal` names the asset and its job only. A server down
  # does not inhibit them: behind HAProxy its assets move to another replica,
  # and one still silent then is an asset nobody monitors.
  - source_matchers: ['alertname="GearwatchAgentSilent"']
    target_matchers: ['alertname="GearwatchAssetStuckLearning"']
    equal: [job, asset]

receivers:
  - name: on-call
    webhook_configs:
      - url: http://127.0.0.1:5001/gearwatch/page
        send_resolved: true
  - name: maintenance
    webhook_configs:
      - url: http://127.0.0.1:5001/gearwatch/warning
        send_resolved: true
