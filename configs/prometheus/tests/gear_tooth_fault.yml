# GearToothFault: pages on a sustained optimal_filter or gear_health fault only,
# each alert naming the detector that raised it.
#
# Series are scraped every 15 s. A gearbox sends 250 revolutions per scrape
# (1000 rpm). "Fault from 10m15s" means every revolution from then on is
# flagged (C_dd = 1), so the flagged fraction over 10 minutes reaches 0.5 at
# about 15m15s and the alert is pending from then, firing 5 minutes later.

rule_files:
  - ../gearwatch.rules.yml

evaluation_interval: 15s

tests:
  - name: a sustained fault pages after the debounce, with the asset label; healthy assets and baselines stay quiet
    interval: 15s
    input_series:
      # gearbox-01: healthy for 10 minutes, then faulty.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x40 250+250x79'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x40 1x79'
      - series: 'gearwatch_score{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '0.8x40 3.25x79'
      - series: 'gearwatch_threshold{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-01",detector="optimal_filter"}'
        values: '1.9x120'
      # gearbox-02: healthy by the optimal filter the whole time...
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-02"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-02",detector="optimal_filter"}'
        values: '0x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-02",detector="optimal_filter"}'
        values: '0x120'
      # ...while the kurtosis baseline flags every revolution: baselines never page.
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-02",detector="kurtosis"}'
        values: '0+250x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",site="lyon",plant="press-line-2",asset="gearbox-02",detector="kurtosis"}'
        values: '1x120'
    alert_rule_test:
      - eval_time: 10m
        alertname: GearToothFault
        exp_alerts: []
      # Fraction past 0.5 and the gauge at 1, but not yet for 5 minutes: still
      # pending. Without `for:` this would fire.
      - eval_time: 18m
        alertname: GearToothFault
        exp_alerts: []
      - eval_time: 22m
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
              description: "Detector optimal_filter on asset gearbox-01 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = 3.25 against S_d = 1.9."
              runbook: docs/deployment.md#geartoothfault

  - name: a single flagged revolution does not page
    interval: 15s
    input_series:
      # One revolution flagged at 5m (the gauge shows it for one scrape), then healthy.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x19 1x100'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x19 1 0x100'
    alert_rule_test:
      - eval_time: 5m
        alertname: GearToothFault
        exp_alerts: []
      - eval_time: 12m
        alertname: GearToothFault
        exp_alerts: []
      - eval_time: 30m
        alertname: GearToothFault
        exp_alerts: []

  - name: a flagged last revolution before the agent stopped does not page
    interval: 15s
    input_series:
      # The last revolution, at 5m, was flagged; then the agent stops. The gauge
      # keeps saying 1 but no new revolution is flagged: the counters hold the
      # alert back (GearwatchAgentSilent reports the silence instead).
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01"}'
        values: '0+250x20 5000x100'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x19 1x100'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x19 1x100'
    alert_rule_test:
      - eval_time: 12m
        alertname: GearToothFault
        exp_alerts: []
      - eval_time: 30m
        alertname: GearToothFault
        exp_alerts: []

  - name: a fault flagging most but not all revolutions pages although the gauge flickers
    interval: 15s
    input_series:
      # 60 % of revolutions flagged; the revolution a scrape samples is flagged
      # at every other scrape only. The instant gauge is never 1 for 5 minutes
      # straight, so this guards the gauge's 2-minute window.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0+150x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0'
    alert_rule_test:
      - eval_time: 30m
        alertname: GearToothFault
        exp_alerts:
          - exp_labels:
              severity: page
              job: gearwatch
              asset: gearbox-01
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-01: optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-01 has flagged 60% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault

  - name: a borderline asset flagging under half of its revolutions does not page
    interval: 15s
    input_series:
      # A score hovering at S_d: 30 % of revolutions flagged. For the
      # dashboards' flagged fraction, not for the pager.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0+75x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1'
    alert_rule_test:
      - eval_time: 30m
        alertname: GearToothFault
        exp_alerts: []

  - name: a recovered asset resolves
    interval: 15s
    input_series:
      # Faulty from the start; repaired (and re-learned) at 25m: C_dd back to 0
      # although the 10-minute fraction stays above 0.5 until about 30m.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01"}'
        values: '0+250x160'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0+250x100 25000x60'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '1x100 0x60'
    alert_rule_test:
      - eval_time: 24m
        alertname: GearToothFault
        exp_alerts:
          - exp_labels:
              severity: page
              job: gearwatch
              asset: gearbox-01
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-01: optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-01 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault
      # Within the gauge's 2-minute window: still firing.
      - eval_time: 26m
        alertname: GearToothFault
        exp_alerts:
          - exp_labels:
              severity: page
              job: gearwatch
              asset: gearbox-01
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-01: optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-01 has flagged 90% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault
      # No flagged revolution for 2 minutes: resolved, while the fraction is still high.
      - eval_time: 27m30s
        alertname: GearToothFault
        exp_alerts: []
      - eval_time: 40m
        alertname: GearToothFault
        exp_alerts: []

  - name: gear_health pages alone and is named; both detectors give two alerts; other detectors never page
    interval: 15s
    input_series:
      # gearbox-01: gear_health flags every revolution from 10m15s, the optimal filter nothing.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="gear_health"}'
        values: '0x40 250+250x79'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="gear_health"}'
        values: '0x40 1x79'
      - series: 'gearwatch_score{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="gear_health"}'
        values: '1x40 9.5x79'
      - series: 'gearwatch_threshold{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="gear_health"}'
        values: '3.1x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-01",detector="optimal_filter"}'
        values: '0x120'
      # gearbox-02: both page-worthy detectors flag from the start.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-02"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-02",detector="gear_health"}'
        values: '0+250x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-02",detector="gear_health"}'
        values: '1x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-02",detector="optimal_filter"}'
        values: '0+250x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-02",detector="optimal_filter"}'
        values: '1x120'
      # gearbox-03: a single gear indicator and the RMS baseline flag everything; neither pages.
      - series: 'gearwatch_revolutions_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-03"}'
        values: '0+250x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-03",detector="fm4"}'
        values: '0+250x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-03",detector="fm4"}'
        values: '1x120'
      - series: 'gearwatch_revolutions_flagged_total{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-03",detector="rms"}'
        values: '0+250x120'
      - series: 'gearwatch_cdd{job="gearwatch",instance="127.0.0.1:9109",asset="gearbox-03",detector="rms"}'
        values: '1x120'
    alert_rule_test:
      - eval_time: 18m
        alertname: GearToothFault
        exp_alerts:
          - exp_labels:
              severity: page
              job: gearwatch
              asset: gearbox-02
              detector: gear_health
            exp_annotations:
              summary: "Gear fault on gearbox-02: gear_health C_dd = 1"
              description: "Detector gear_health on asset gearbox-02 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault
          - exp_labels:
              severity: page
              job: gearwatch
              asset: gearbox-02
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-02: optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-02 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault
      - eval_time: 22m
        alertname: GearToothFault
        exp_alerts:
          - exp_labels:
              severity: page
              job: gearwatch
              asset: gearbox-01
              detector: gear_health
            exp_annotations:
              summary: "Gear fault on gearbox-01: gear_health C_dd = 1"
              description: "Detector gear_health on asset gearbox-01 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = 9.5 against S_d = 3.1."
              runbook: docs/deployment.md#geartoothfault
          - exp_labels:
              severity: page
              job: gearwatch
              asset: gearbox-02
              detector: gear_health
            exp_annotations:
              summary: "Gear fault on gearbox-02: gear_health C_dd = 1"
              description: "Detector gear_health on asset gearbox-02 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault
          - exp_labels:
              severity: page
              job: gearwatch
              asset: gearbox-02
              detector: optimal_filter
            exp_annotations:
              summary: "Gear fault on gearbox-02: optimal_filter C_dd = 1"
              description: "Detector optimal_filter on asset gearbox-02 has flagged 100% of the revolutions of the last 10 minutes. Last revolution: score = n/a against S_d = n/a."
              runbook: docs/deployment.md#geartoothfault
