# The recording rules: what the alerts and dashboards build on.

rule_files:
  - ../gearwatch.rules.yml

evaluation_interval: 15s

tests:
  - name: revolutions rate, flagged fraction per detector, rejected frames rate
    interval: 15s
    input_series:
      # 250 revolutions per scrape: 16.7 rev/s (1000 rpm).
      - series: 'gearwatch_revolutions_total{job="gearwatch",site="lyon",asset="gearbox-01"}'
        values: '0+250x80'
      # optimal_filter flags 150 of every 250 revolutions, kurtosis none.
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",site="lyon",asset="gearbox-01",detector="optimal_filter"}'
        values: '0+150x80'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",site="lyon",asset="gearbox-01",detector="kurtosis"}'
        values: '0x80'
      - series: 'gearwatch_frames_rejected_total{job="gearwatch",site="lyon",asset="gearbox-01",reason="wrong_length"}'
        values: '0+3x80'
    promql_expr_test:
      - expr: asset:gearwatch_revolutions:rate5m
        eval_time: 15m
        exp_samples:
          - labels: 'asset:gearwatch_revolutions:rate5m{job="gearwatch",site="lyon",asset="gearbox-01"}'
            value: 16.666666666666668
      # The target labels (site) and the asset stay on the fraction: the alerts need them.
      - expr: asset_detector:gearwatch_revolutions_flagged:ratio_rate10m
        eval_time: 15m
        exp_samples:
          - labels: 'asset_detector:gearwatch_revolutions_flagged:ratio_rate10m{job="gearwatch",site="lyon",asset="gearbox-01",detector="optimal_filter"}'
            value: 0.6
          - labels: 'asset_detector:gearwatch_revolutions_flagged:ratio_rate10m{job="gearwatch",site="lyon",asset="gearbox-01",detector="kurtosis"}'
            value: 0
      - expr: asset_reason:gearwatch_frames_rejected:rate5m
        eval_time: 15m
        exp_samples:
          - labels: 'asset_reason:gearwatch_frames_rejected:rate5m{job="gearwatch",site="lyon",asset="gearbox-01",reason="wrong_length"}'
            value: 0.2

  - name: a silent asset has no flagged fraction (NaN, never compared true)
    interval: 15s
    input_series:
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01"}'
        values: '0+250x20 5000x60'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0+250x20 5000x60'
    promql_expr_test:
      - expr: asset_detector:gearwatch_revolutions_flagged:ratio_rate10m >= 0
        eval_time: 20m
        exp_samples: []
