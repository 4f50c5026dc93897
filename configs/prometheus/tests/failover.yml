# An asset moving between server replicas (docs/scale-out.md): HAProxy routes
# each asset to one replica; when that replica dies or hangs, the agent's
# stream lands on another one, which loads the asset's state from the shared
# store and carries its counters on. Two replicas, A = 10.0.0.1:9109 and
# B = 10.0.0.2:9109, with the same target labels (site, plant).
#
# Series are scraped every 15 s; a gearbox sends 250 revolutions per scrape.
# "The asset moves at 10m": A serves it until 10m, B from 10m15s on, its
# counters continuing from A's last committed values. A killed replica's
# series end with a staleness marker (its scrape fails); a replica that
# lives on and still exports the asset (today's server keeps every asset it
# ever served) holds its last values, frozen.
#
# Fault from the start: every revolution flagged, so GearToothFault is pending
# from 15s (two samples) and firing from 5m15s.

rule_files:
  - ../gearwatch.rules.yml

evaluation_interval: 15s

tests:
  - name: a faulty asset moving from a killed replica to another keeps its page firing, never resolved or re-fired
    interval: 15s
    input_series:
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="10.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '0+250x40 stale'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="10.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '0+250x40 stale'
      - series: 'gearwatch_cdd{job="gearwatch",instance="10.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '1x40 stale'
      - series: 'gearwatch_score{job="gearwatch",instance="10.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '3.25x40 stale'
      - series: 'gearwatch_threshold{job="gearwatch",instance="10.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '1.9x40 stale'
      - series: 'gearwatch_last_revolution_timestamp_seconds{job="gearwatch",instance="10.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '0+15x40 stale'
      # B takes gearbox-01 over at 10m15s, from A's committed counters.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '_x41 10250+250x79'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '_x41 10250+250x79'
      - series: 'gearwatch_cdd{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '_x41 1x79'
      - series: 'gearwatch_score{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '_x41 3.5x79'
      - series: 'gearwatch_threshold{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '_x41 1.9x79'
      - series: 'gearwatch_last_revolution_timestamp_seconds{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '_x41 615+15x79'
    alert_rule_test:
      - eval_time: 9m45s
        alertname: GearToothFault
        exp_alerts: &fault_on_a
          - exp_labels:
              severity: page
              job: gearwatch
              site: lyon
              plant: press-line-2
              asset: gearbox-01
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-01 (press-line-2): optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-01 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = 3.25 against S_d = 1.9."
              runbook: docs/deployment.md#geartoothfault
      # A's scrape has failed and B has not been scraped yet: A's samples still
      # fill the windows (no replica has a last score to show for this moment).
      - eval_time: 10m15s
        alertname: GearToothFault
        exp_alerts:
          - exp_labels:
              severity: page
              job: gearwatch
              site: lyon
              plant: press-line-2
              asset: gearbox-01
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-01 (press-line-2): optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-01 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault
      # Both replicas' samples in the windows (the score is the higher one, B's),
      # then B's alone; at no time pending again. Per instance, the alert of A
      # resolved at 12m and B's fired at 15m30s.
      - eval_time: 11m
        alertname: GearToothFault
        exp_alerts: &fault_on_b
          - exp_labels:
              severity: page
              job: gearwatch
              site: lyon
              plant: press-line-2
              asset: gearbox-01
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-01 (press-line-2): optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-01 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = 3.5 against S_d = 1.9."
              runbook: docs/deployment.md#geartoothfault
      - eval_time: 12m15s
        alertname: GearToothFault
        exp_alerts: *fault_on_b
      - eval_time: 13m30s
        alertname: GearToothFault
        exp_alerts: *fault_on_b
      - eval_time: 15m
        alertname: GearToothFault
        exp_alerts: *fault_on_b
      - eval_time: 25m
        alertname: GearToothFault
        exp_alerts: *fault_on_b
      # B streams: not silent, although A's series ended.
      - eval_time: 17m
        alertname: GearwatchAgentSilent
        exp_alerts: []
    promql_expr_test:
      # The alert has been active since 15s all along: its `for:` clock never
      # restarted (ALERTS_FOR_STATE holds the time it became active).
      - expr: ALERTS_FOR_STATE{alertname="GearToothFault"}
        eval_time: 14m
        exp_samples:
          - labels: 'ALERTS_FOR_STATE{alertname="GearToothFault",severity="page",job="gearwatch",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
            value: 15
      # The fleet-level series carry on across the move, one per asset.
      - expr: asset:gearwatch_last_revolution_timestamp_seconds:max
        eval_time: 11m
        exp_samples:
          - labels: 'asset:gearwatch_last_revolution_timestamp_seconds:max{job="gearwatch",site="lyon",plant="press-line-2",asset="gearbox-01"}'
            value: 660
      - expr: asset:gearwatch_revolutions:increase5m
        eval_time: 11m
        exp_samples:
          - labels: 'asset:gearwatch_revolutions:increase5m{job="gearwatch",site="lyon",plant="press-line-2",asset="gearbox-01"}'
            value: 5000
      - expr: asset_detector:gearwatch_revolutions_flagged:ratio_rate10m
        eval_time: 11m
        exp_samples:
          - labels: 'asset_detector:gearwatch_revolutions_flagged:ratio_rate10m{job="gearwatch",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
            value: 1

  - name: a replica still exporting an asset it lost holds neither the page of the asset repaired on its new owner nor a silent alert
    interval: 15s
    input_series:
      # A lives on and keeps gearbox-01's last values, frozen, after 10m:
      # among them C_dd = 1.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="10.0.0.1:9109",site="lyon",asset="gearbox-01"}'
        values: '0+250x40 10000x99'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="10.0.0.1:9109",site="lyon",asset="gearbox-01",detector="optimal_filter"}'
        values: '0+250x40 10000x99'
      - series: 'gearwatch_cdd{job="gearwatch",instance="10.0.0.1:9109",site="lyon",asset="gearbox-01",detector="optimal_filter"}'
        values: '1x140'
      - series: 'gearwatch_last_revolution_timestamp_seconds{job="gearwatch",instance="10.0.0.1:9109",site="lyon",asset="gearbox-01"}'
        values: '0+15x40 600x99'
      # B serves it from 10m15s; the gear is repaired and re-learned at 20m:
      # no revolution flagged from then on.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="10.0.0.2:9109",site="lyon",asset="gearbox-01"}'
        values: '_x41 10250+250x98'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="10.0.0.2:9109",site="lyon",asset="gearbox-01",detector="optimal_filter"}'
        values: '_x41 10250+250x39 20000x59'
      - series: 'gearwatch_cdd{job="gearwatch",instance="10.0.0.2:9109",site="lyon",asset="gearbox-01",detector="optimal_filter"}'
        values: '_x41 1x39 0x59'
      - series: 'gearwatch_last_revolution_timestamp_seconds{job="gearwatch",instance="10.0.0.2:9109",site="lyon",asset="gearbox-01"}'
        values: '_x41 615+15x98'
    alert_rule_test:
      - eval_time: 19m
        alertname: GearToothFault
        exp_alerts: &fault
          - exp_labels:
              severity: page
              job: gearwatch
              site: lyon
              asset: gearbox-01
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-01: optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-01 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault
      # Resolved 2 minutes after B's last flagged revolution, while A's frozen
      # C_dd is still 1 and the 10-minute fraction still above 0.5 (0.75).
      - eval_time: 22m30s
        alertname: GearToothFault
        exp_alerts: []
      - eval_time: 30m
        alertname: GearToothFault
        exp_alerts: []
      # A's counter has been frozen for 7 minutes: per instance, A's own
      # silent alert would fire at 16m15s. B hears the asset: none.
      - eval_time: 17m
        alertname: GearwatchAgentSilent
        exp_alerts: []
      - eval_time: 34m
        alertname: GearwatchAgentSilent
        exp_alerts: []

  - name: an asset silent on every replica fires one silent alert, without the replica
    interval: 15s
    input_series:
      # gearbox-01 moves from A to B at 5m (A keeps its values, frozen); its
      # agent stops at 15m: no replica hears it any more.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="10.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '0+250x20 5000x119'
      - series: 'gearwatch_last_revolution_timestamp_seconds{job="gearwatch",instance="10.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '0+15x20 300x119'
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '_x21 5250+250x39 15000x79'
      - series: 'gearwatch_last_revolution_timestamp_seconds{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '_x21 315+15x39 900x79'
      # gearbox-02 streams to B the whole time.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-2",asset="gearbox-02"}'
        values: '0+250x140'
    alert_rule_test:
      # A silent for 7 minutes, B streaming: nothing (per instance: A's alert).
      - eval_time: 12m
        alertname: GearwatchAgentSilent
        exp_alerts: []
      # Silent everywhere for 5m30s: pending, not yet for 1 minute.
      - eval_time: 20m30s
        alertname: GearwatchAgentSilent
        exp_alerts: []
      - eval_time: 21m30s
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
