# GearwatchAgentSilent: no revolution from an asset in the last 5 minutes (the
# range in the rule's expression), for 1 minute. If you change the silence time
# in gearwatch.rules.yml, shift the eval times here by the same amount.
#
# Series are scraped every 15 s; a gearbox sends 250 revolutions per scrape.

rule_files:
  - ../gearwatch.rules.yml

evaluation_interval: 15s

tests:
  - name: a silent agent fires after the configured time and resolves when it comes back
    interval: 15s
    input_series:
      # gearbox-01 streams until 5m, is silent until 20m, then streams again.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '0+250x20 5000x59 5250+250x40'
      # The unix time of its last revolution (test time starts at 0).
      - series: 'gearwatch_last_revolution_timestamp_seconds{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '0+15x20 300x59 1215+15x40'
      # gearbox-02 streams the whole time.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-02"}'
        values: '0+250x120'
      - series: 'gearwatch_last_revolution_timestamp_seconds{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-02"}'
        values: '0+15x120'
    alert_rule_test:
      # Silent for 4m45s: the 5-minute window still holds the last revolutions.
      - eval_time: 9m45s
        alertname: GearwatchAgentSilent
        exp_alerts: []
      # Silent for more than 5 minutes, but not yet for the 1 minute of `for:`.
      - eval_time: 10m45s
        alertname: GearwatchAgentSilent
        exp_alerts: []
      - eval_time: 11m30s
        alertname: GearwatchAgentSilent
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              site: lyon
              plant: press-line-2
              asset: gearbox-01
            exp_annotations:
              summary: "No revolutions from gearbox-01"
              description: "No gearwatch server has received a revolution from asset gearbox-01 for more than 5 minutes (the last one 6m 30s ago): the agent is stopped, cannot reach the server, or the machine is not turning. Its gear is not monitored."
              runbook: docs/deployment.md#gearwatchagentsilent
      - eval_time: 20m30s
        alertname: GearwatchAgentSilent
        exp_alerts: []

  - name: an asset that has sent nothing since the server started fires too, a new asset only after the silence time
    interval: 15s
    input_series:
      # The server serves gearbox-03 (its life total restored from the state
      # store) but its agent never connected: no last-revolution timestamp.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-03"}'
        values: '90000x40'
      # gearbox-04 is new; its agent starts 3 minutes after it appears.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-04"}'
        values: '0x12 250+250x28'
    alert_rule_test:
      - eval_time: 3m
        alertname: GearwatchAgentSilent
        exp_alerts: []
      # Known for 5 minutes, silent all along: pending, not yet for 1 minute.
      - eval_time: 5m45s
        alertname: GearwatchAgentSilent
        exp_alerts: []
      - eval_time: 6m30s
        alertname: GearwatchAgentSilent
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              asset: gearbox-03
            exp_annotations:
              summary: "No revolutions from gearbox-03"
              description: "No gearwatch server has received a revolution from asset gearbox-03 for more than 5 minutes (none since the server started): the agent is stopped, cannot reach the server, or the machine is not turning. Its gear is not monitored."
              runbook: docs/deployment.md#gearwatchagentsilent
