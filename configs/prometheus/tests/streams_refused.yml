# GearwatchStreamsRefused: agents the server will not let in. Series are
# scraped every 15 s; the counter exists at 0 for every reason from the
# server's start, as the server exports it.

rule_files:
  - ../gearwatch.rules.yml

evaluation_interval: 15s

tests:
  - name: an agent refused continuously fires per reason; a single refusal does not
    interval: 15s
    input_series:
      # A mistyped asset id under `unknown_assets: refuse`: its agent restarts
      # every 5 s from 5m on, 3 refusals per scrape.
      - series: 'gearwatch_streams_refused_total{job="gearwatch",instance="127.0.0.1:9109",reason="unknown_asset"}'
        values: '0x19 3+3x80'
      # One agent reconnected before its dead connection was dropped, once, at 5m.
      - series: 'gearwatch_streams_refused_total{job="gearwatch",instance="127.0.0.1:9109",reason="asset_streaming"}'
        values: '0x19 1x80'
      # No refusal of this reason at all: 0 from the start.
      - series: 'gearwatch_streams_refused_total{job="gearwatch",instance="127.0.0.1:9109",reason="too_many_assets"}'
        values: '0x100'
    alert_rule_test:
      # Refusing for 9 minutes: pending, not yet 10.
      - eval_time: 14m
        alertname: GearwatchStreamsRefused
        exp_alerts: []
      - eval_time: 16m
        alertname: GearwatchStreamsRefused
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              instance: 127.0.0.1:9109
              reason: unknown_asset
            exp_annotations:
              summary: "gearwatch server 127.0.0.1:9109 refuses agent streams: unknown_asset"
              description: "The server at 127.0.0.1:9109 has refused agent streams with reason unknown_asset (0.2 refusals/s over 5 minutes, for more than 10 minutes). The refused agents send nothing: their assets are not monitored. The server log names the agent, its address and the assets."
              runbook: docs/deployment.md#gearwatchstreamsrefused

  - name: refusals that stop resolve the alert
    interval: 15s
    input_series:
      # Refused from 5m to 20m, then the agent's config is fixed.
      - series: 'gearwatch_streams_refused_total{job="gearwatch",instance="127.0.0.1:9109",reason="too_many_assets"}'
        values: '0x19 1+1x59 60x60'
    alert_rule_test:
      - eval_time: 19m
        alertname: GearwatchStreamsRefused
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              instance: 127.0.0.1:9109
              reason: too_many_assets
            exp_annotations:
              summary: "gearwatch server 127.0.0.1:9109 refuses agent streams: too_many_assets"
              description: "The server at 127.0.0.1:9109 has refused agent streams with reason too_many_assets (0.0667 refusals/s over 5 minutes, for more than 10 minutes). The refused agents send nothing: their assets are not monitored. The server log names the agent, its address and the assets."
              runbook: docs/deployment.md#gearwatchstreamsrefused
      - eval_time: 26m
        alertname: GearwatchStreamsRefused
        exp_alerts: []
