# An asset of two accelerometers (channels de and nde, README "Metrics"):
# GearToothFault fires per (asset, channel, detector), naming the channel; the
# asset-level decision (asset_detector:gearwatch_cdd:max_over_channels) is 1
# when any channel's C_dd is 1; the default channel of an asset wired with named
# channels only (its counter at 0, learning at 0) raises neither
# GearwatchAgentSilent nor GearwatchAssetStuckLearning.
#
# Scraped every 15 s, 250 revolutions per scrape on each channel; nde flags
# every revolution from 10m15s (as gear_tooth_fault.yml's gearbox-01), de none.

rule_files:
  - ../gearwatch.rules.yml

evaluation_interval: 15s

tests:
  - name: one faulty channel of two pages for that channel only, and flags the asset
    interval: 15s
    input_series:
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig"}'
        values: '0x120'
      - series: 'gearwatch_learning_progress_ratio{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",detector="gear_health"}'
        values: '0x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",detector="gear_health"}'
        values: '0x120'
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="de"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="de",detector="gear_health"}'
        values: '0x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="de",detector="gear_health"}'
        values: '0x120'
      - series: 'gearwatch_learning_progress_ratio{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="de",detector="gear_health"}'
        values: '1x120'
      - series: 'gearwatch_score{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="de",detector="gear_health"}'
        values: '0.7x120'
      - series: 'gearwatch_threshold{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="de",detector="gear_health"}'
        values: '1.1x120'
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="nde"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="nde",detector="gear_health"}'
        values: '0x40 250+250x79'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="nde",detector="gear_health"}'
        values: '0x40 1x79'
      - series: 'gearwatch_learning_progress_ratio{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="nde",detector="gear_health"}'
        values: '1x120'
      - series: 'gearwatch_score{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="nde",detector="gear_health"}'
        values: '0.8x40 4.5x79'
      - series: 'gearwatch_threshold{job="gearwatch",instance="127.0.0.1:9109",plant="test-rig",asset="rig",channel="nde",detector="gear_health"}'
        values: '1.2x120'
    promql_expr_test:
      - expr: asset_detector:gearwatch_cdd:max_over_channels
        eval_time: 5m
        exp_samples:
          - labels: 'asset_detector:gearwatch_cdd:max_over_channels{job="gearwatch",plant="test-rig",asset="rig",detector="gear_health"}'
            value: 0
      - expr: asset_detector:gearwatch_cdd:max_over_channels
        eval_time: 12m
        exp_samples:
          - labels: 'asset_detector:gearwatch_cdd:max_over_channels{job="gearwatch",plant="test-rig",asset="rig",detector="gear_health"}'
            value: 1
    alert_rule_test:
      - eval_time: 18m
        alertname: GearToothFault
        exp_alerts: []
      - eval_time: 22m
        alertname: GearToothFault
        exp_alerts:
          - exp_labels:
              severity: page
              job: gearwatch
              plant: test-rig
              asset: rig
              channel: nde
              detector: gear_health
            exp_annotations:
              summary: "Gear fault on rig (test-rig) channel nde: gear_health C_dd = 1"
              description: "Detector gear_health on asset rig (channel nde) has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = 4.5 against S_d = 1.2."
              runbook: docs/deployment.md#geartoothfault
      - eval_time: 29m
        alertname: GearwatchAgentSilent
        exp_alerts: []
      - eval_time: 29m
        alertname: GearwatchAssetStuckLearning
        exp_alerts: []

  - name: a two-channel asset whose agent stops is silent once, not once per channel
    interval: 15s
    input_series:
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="rig"}'
        values: '0x60'
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="rig",channel="de"}'
        values: '0+250x20 5000x40'
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="rig",channel="nde"}'
        values: '0+250x20 5000x40'
    alert_rule_test:
      - eval_time: 6m
        alertname: GearwatchAgentSilent
        exp_alerts: []
      - eval_time: 12m
        alertname: GearwatchAgentSilent
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              asset: rig
            exp_annotations:
              summary: "No revolutions from rig"
              description: "No gearwatch server has received a revolution from asset rig for more than 5 minutes (none since the server started): the agent is stopped, cannot reach the server, or the machine is not turning. Its gear is not monitored."
              runbook: docs/deployment.md#gearwatchagentsilent
