# The alerts on the monitoring itself: rejected frames, learning stuck,
# detector errors, server down. Series are scraped every 15 s.

rule_files:
  - ../gearwatch.rules.yml

evaluation_interval: 15s

tests:
  - name: frames rejected continuously fire per asset and reason; a single burst does not
    interval: 15s
    input_series:
      # gearbox-01: 4 frames of the wrong length per scrape from 5m on.
      - series: 'gearwatch_frames_rejected_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",reason="wrong_length"}'
        values: '0x19 4+4x100'
      # gearbox-02: one burst of 3 non-finite frames at 5m, then none.
      - series: 'gearwatch_frames_rejected_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-02",reason="non_finite"}'
        values: '0x19 3x100'
    alert_rule_test:
      # Rejecting for 9 minutes: pending, not yet 10.
      - eval_time: 14m
        alertname: GearwatchFramesRejected
        exp_alerts: []
      - eval_time: 16m
        alertname: GearwatchFramesRejected
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              asset: gearbox-01
              reason: wrong_length
            exp_annotations:
              summary: "Frames from gearbox-01 rejected: wrong_length"
              description: "gearwatch rejects frames from asset gearbox-01 with reason wrong_length (0.267 frames/s over 5 minutes, for more than 10 minutes). Rejected revolutions are not monitored."
              runbook: docs/deployment.md#gearwatchframesrejected

  - name: an asset whose learning does not progress fires; slow and finished learners do not
    interval: 15s
    input_series:
      # gearbox-01 stops learning at 20 % (at 2m30s).
      - series: 'gearwatch_learning_progress_ratio{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0+0.02x10 0.2x200'
      # gearbox-02 turns slowly: 10 % more every 10 minutes.
      - series: 'gearwatch_learning_progress_ratio{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-02",detector="optimal_filter"}'
        values: '0x39 0.1x39 0.2x39 0.3x39 0.4x39 0.5x10'
      # gearbox-03 finished learning: monitoring.
      - series: 'gearwatch_learning_progress_ratio{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-03",detector="optimal_filter"}'
        values: '1x210'
    alert_rule_test:
      # Unchanged for 30 minutes from 32m30s on: pending, not yet for 15 minutes.
      - eval_time: 45m
        alertname: GearwatchAssetStuckLearning
        exp_alerts: []
      - eval_time: 48m
        alertname: GearwatchAssetStuckLearning
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              asset: gearbox-01
              detector: optimal_filter
            exp_annotations:
              summary: "gearbox-01 stuck learning (optimal_filter)"
              description: "Detector optimal_filter on asset gearbox-01 has been at 20% of its learning period for more than 45 minutes; it decides nothing until learning completes."
              runbook: docs/deployment.md#gearwatchassetstucklearning

  - name: a detector raising continuously fires; a single error does not
    interval: 15s
    input_series:
      # cepstrum on gearbox-01 raises on every revolution batch from 5m on.
      - series: 'gearwatch_detector_errors_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="cepstrum"}'
        values: '0x19 1+1x100'
      # kurtosis on gearbox-01 raised once, at 5m.
      - series: 'gearwatch_detector_errors_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="kurtosis"}'
        values: '0x19 1x100'
      - series: 'gearwatch_detector_errors_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x120'
    alert_rule_test:
      - eval_time: 14m
        alertname: GearwatchDetectorErrors
        exp_alerts: []
      - eval_time: 16m
        alertname: GearwatchDetectorErrors
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              asset: gearbox-01
              detector: cepstrum
            exp_annotations:
              summary: "Detector cepstrum failing on gearbox-01"
              description: "Detector cepstrum on asset gearbox-01 has kept raising for more than 10 minutes (0.0667 errors/s over the last 5 minutes); its C_dd is not updated for the revolutions it fails on."
              runbook: docs/deployment.md#gearwatchdetectorerrors

  - name: a server that cannot be scraped for 2 minutes fires and resolves when back
    interval: 15s
    input_series:
      # Down from 2m45s to 7m30s.
      - series: 'up{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2"}'
        values: '1x10 0x20 1x20'
      - series: 'up{job="gearwatch",instance="10.0.0.2:9109",site="lyon",plant="press-line-3"}'
        values: '1x50'
      # Another job down: not ours.
      - series: 'up{job="node",instance="127.0.0.1:9100"}'
        values: '0x50'
    alert_rule_test:
      # Down for 1m15s: pending.
      - eval_time: 4m
        alertname: GearwatchServerDown
        exp_alerts: []
      - eval_time: 5m
        alertname: GearwatchServerDown
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              instance: 127.0.0.1:9109
              site: lyon
              plant: press-line-2
            exp_annotations:
              summary: "gearwatch server 127.0.0.1:9109 down"
              description: "Prometheus has failed to scrape the gearwatch server at 127.0.0.1:9109 for more than 2 minutes. No asset behind it is monitored."
              runbook: docs/deployment.md#gearwatchserverdown
      - eval_time: 8m
        alertname: GearwatchServerDown
        exp_alerts: []

  - name: a sensor fault that persists fires; a single clipped revolution does not
    interval: 15s
    input_series:
      # gearbox-01 clips on every batch from 5m on.
      - series: 'gearwatch_sensor_faults_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",kind="clipping"}'
        values: '0x19 1+1x100'
      # gearbox-02 clipped once, at 5m.
      - series: 'gearwatch_sensor_faults_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-02",kind="clipping"}'
        values: '0x19 1x100'
    alert_rule_test:
      - eval_time: 14m
        alertname: GearwatchSensorFault
        exp_alerts: []
      - eval_time: 16m
        alertname: GearwatchSensorFault
        exp_alerts:
          - exp_labels:
              severity: warning
              job: gearwatch
              asset: gearbox-01
              kind: clipping
            exp_annotations:
              summary: "Sensor fault on gearbox-01: clipping"
              description: "gearwatch keeps revolutions of asset gearbox-01 from its detectors for clipping (0.0667 revolutions/s over 5 minutes, for more than 10 minutes). Check the sensor, its cable and amplifier range (clipping, flat_line) or the encoder (missed_pulse)."
              runbook: docs/deployment.md#gearwatchsensorfault
