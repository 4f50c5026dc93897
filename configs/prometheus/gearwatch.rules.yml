# Recording and alerting rules for gearwatch.
#
# Load by path from prometheus.yml (`rule_files: [gearwatch.rules.yml]`, resolved
# relative to prometheus.yml). Unit tests: `promtool test rules configs/prometheus/tests/*.yml`.
# Runbooks: docs/deployment.md, one section per alert (the `runbook` annotation).
#
# Severities: `page` wakes someone (only GearToothFault: the optimal_filter or the
# gear_health detector says a gear is damaged); `warning` is for the working day
# (the monitoring itself is impaired). The Alertmanager example routes on these
# two values.
#
# Every series keeps the target labels of the scrape (job, site, plant), so
# alerts name the plant as well as the asset.
#
# REPLICAS (docs/scale-out.md): an asset is served by one server replica at a
# time, and a failover moves it to another. Everything about an asset is
# therefore aggregated over the labels that name a replica: `instance` (the
# scrape target, always there) and `pod` and `replica`, the two such labels
# deployments add (Kubernetes' pod name; a `replica` target label in file_sd).
# An asset's series, and so its alerts, keep the same labels whichever replica
# serves it: a page does not resolve and re-fire when its asset moves, and a
# replica that still exports an asset it no longer serves (frozen values) does
# not raise a silent-agent alert of its own. A deployment with another
# per-replica label adds it to every `without (instance, pod, replica)` below
# (or drops it with `metric_relabel_configs`). Every replica's target must
# carry the same other target labels (job, site, plant). The alerts about one
# server (GearwatchServerDown, GearwatchStreamsRefused) stay per `instance`.

groups:
  # One group: its rules are evaluated in order, so the alerts below always see
  # the recording rules of the same evaluation, never those of the previous one.
  - name: gearwatch
    rules:
      # Revolutions per second reaching the servers, per asset (the shaft speed
      # in rev/s while the agent keeps up; 0 when the agent is silent). Summed
      # over replicas: during a failover the old replica's rate fades out of the
      # window as the new one's fills it.
      - record: asset:gearwatch_revolutions:rate5m
        expr: sum without (instance, pod, replica) (rate(gearwatch_revolutions_total[5m]))

      # Revolutions received in the last 5 minutes per asset, from all its
      # channels and whichever replicas served it: the fleet-level series
      # GearwatchAgentSilent reads (0 = no replica heard from the asset).
      # THE SILENCE TIME IS ITS `5m` (see GearwatchAgentSilent).
      - record: asset:gearwatch_revolutions:increase5m
        expr: sum without (instance, pod, replica, channel) (increase(gearwatch_revolutions_total[5m]))

      # Unix time of the asset's newest revolution on any replica: a replica
      # that lost the asset keeps an older time, the one serving it the newest.
      - record: asset:gearwatch_last_revolution_timestamp_seconds:max
        expr: max without (instance, pod, replica) (gearwatch_last_revolution_timestamp_seconds)

      # Fraction of the last 10 minutes' revolutions with C_dd = 1, per asset and
      # detector. Built on the counters, so no revolution between two scrapes is
      # missed; both counters are summed over replicas before the division, so a
      # failover inside the window neither drops nor doubles revolutions. NaN
      # when no revolution arrived in the window (0/0): comparisons with it are
      # false, so a silent asset never looks faulty.
      - record: asset_detector:gearwatch_revolutions_flagged:ratio_rate10m
        expr: |
          sum without (instance, pod, replica) (rate(gearwatch_revolutions_flagged_total[10m]))
            / ignoring (detector) group_left
          sum without (instance, pod, replica) (rate(gearwatch_revolutions_total[10m]))

      # Several vibration channels per asset (README, "Metrics"): every series
      # above and below is per (asset, channel) for a non-default channel and
      # carries its `channel` label; the default channel's series have none.
      # The asset-level decision is this rule: an asset (per detector) is
      # flagged when any of its channels' C_dd is 1 (the max over channels and
      # replicas; for an asset of one channel, its C_dd). GearToothFault itself
      # fires per (asset, channel, detector), so the page says which sensor sees
      # the fault.
      - record: asset_detector:gearwatch_cdd:max_over_channels
        expr: max without (channel, instance, pod, replica) (gearwatch_cdd)

      # Rejected frames per second, per asset and reason.
      - record: asset_reason:gearwatch_frames_rejected:rate5m
        expr: sum without (instance, pod, replica) (rate(gearwatch_frames_rejected_total[5m]))

      # Revolutions kept from the detectors per second, per asset and kind of sensor fault.
      - record: asset_kind:gearwatch_sensor_faults:rate5m
        expr: sum without (instance, pod, replica) (rate(gearwatch_sensor_faults_total[5m]))

      # A gear fault, debounced three ways so one stray revolution pages nobody:
      #   1. at least half of the last 10 minutes' revolutions were flagged
      #      (counters: every revolution counts, not only those a scrape saw;
      #      a stale gauge from a stopped agent does not count),
      #   2. the gauge saw a flagged revolution in the last 2 minutes: the fault
      #      is still there, so a repaired or recovered asset resolves within
      #      2 minutes instead of when the 10-minute fraction drains. Over a
      #      window, not the instant value: a faulty gear flags nearly but not
      #      every revolution, and one healthy-looking revolution sampled by a
      #      scrape must not restart the `for:` clock. Only the gauges of
      #      replicas that received revolutions of the asset in those 2 minutes
      #      count: a replica that lost the asset keeps its last C_dd frozen,
      #      which must not hold the alert of an asset repaired on its new one,
      #   3. both held at every evaluation for 5 minutes (`for:`).
      # A fault appearing abruptly therefore pages after about 10 minutes
      # (5 for the fraction to pass 0.5, 5 of `for:`).
      # Without `instance`: when the asset moves to another replica, the alert
      # keeps its labels, so a firing page stays firing (the old replica's
      # samples fill the windows until the new one's do).
      # Two detectors page, each alone, and the alert carries the `detector`
      # label of the one that raised it (both at once: two alerts): the paper's
      # optimal_filter, and gear_health, the fused gear indicators of the
      # synchronous average (README, "Which detector"). The baselines
      # (kurtosis, cepstrum, rms, the single indicators) never page. THE TWO
      # NAMES ARE THE DETECTOR INSTANCE NAMES of the server's pipeline: an
      # instance configured under another name (`name:` in the pipeline) pages
      # only once it is added to both matchers below.
      # Per channel: an asset of several sensors pages once per faulty channel
      # (the `channel` label, named in the summary), and the score and S_d of the
      # description are that channel's (`channel=""` matches the default one's
      # series, which have no channel label), from the replica serving it.
      - alert: GearToothFault
        expr: |
          asset_detector:gearwatch_revolutions_flagged:ratio_rate10m{detector=~"optimal_filter|gear_health"} >= 0.5
          and
          max without (instance, pod, replica) (
            max_over_time(gearwatch_cdd{detector=~"optimal_filter|gear_health"}[2m])
            and ignoring (detector)
            (increase(gearwatch_revolutions_total[2m]) > 0)
          ) == 1
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "Gear fault on {{ $labels.asset }}{{ with $labels.plant }} ({{ . }}){{ end }}{{ with $labels.channel }} channel {{ . }}{{ end }}: {{ $labels.detector }} C_dd = 1"
          description: >-
            Detector {{ $labels.detector }} on asset {{ $labels.asset }}{{ with $labels.channel }} (channel {{ . }}){{ end }} has flagged
            {{ $value | humanizePercentage }} of the revolutions of the last 10 minutes.
            Last revolution: score = {{ with printf "max(gearwatch_score{job=%q,asset=%q,channel=%q,detector=%q} and ignoring (detector) increase(gearwatch_revolutions_total{job=%q,asset=%q,channel=%q}[2m]) > 0)" $labels.job $labels.asset $labels.channel $labels.detector $labels.job $labels.asset $labels.channel | query }}{{ . | first | value | printf "%.4g" }}{{ else }}n/a{{ end }}
            against S_d = {{ with printf "max(gearwatch_threshold{job=%q,asset=%q,channel=%q,detector=%q} and ignoring (detector) increase(gearwatch_revolutions_total{job=%q,asset=%q,channel=%q}[2m]) > 0)" $labels.job $labels.asset $labels.channel $labels.detector $labels.job $labels.asset $labels.channel | query }}{{ . | first | value | printf "%.4g" }}{{ else }}n/a{{ end }}.
          runbook: docs/deployment.md#geartoothfault

      # No revolution from an asset for 5 minutes, on any replica. THE SILENCE
      # TIME IS THE `5m` OF asset:gearwatch_revolutions:increase5m ABOVE AND
      # THE `offset 5m` HERE: change them together to suit the machine (e.g.
      # `30m` for one that stops for short breaks), with the "5 minutes" of the
      # description and the eval times of configs/prometheus/tests/agent_silent.yml.
      # Built on the revolutions counter (which the server persists), not the
      # last-revolution timestamp, so it also fires for an asset that has sent
      # nothing since the server (re)started and so has no timestamp. The
      # `offset` part waits until the asset has been known for that long: a
      # newly added asset whose agent starts a minute later does not alert.
      # `for: 1m`: the silence is confirmed over several evaluations, not one.
      # Summed over an asset's channels (one agent sends them all, so an asset
      # is silent when none of its channels moved; its default channel's
      # counter stays at 0 when only named channels are wired) and over
      # replicas: a replica that still exports an asset another one now serves
      # adds nothing, and the asset is silent only when no replica hears it.
      # It needs the asset's counter exported by some replica: an asset no
      # replica exports at all (every one dropped it) is invisible here.
      - alert: GearwatchAgentSilent
        expr: |
          asset:gearwatch_revolutions:increase5m == 0
          and
          sum without (instance, pod, replica, channel) (gearwatch_revolutions_total offset 5m)
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "No revolutions from {{ $labels.asset }}"
          description: >-
            No gearwatch server has received a revolution from asset
            {{ $labels.asset }} for more than 5 minutes ({{ with printf "time() - max(gearwatch_last_revolution_timestamp_seconds{job=%q,asset=%q})" $labels.job $labels.asset | query }}the last one {{ . | first | value | humanizeDuration }} ago{{ else }}none since the server started{{ end }}):
            the agent is stopped, cannot reach the server, or the machine is not turning.
            Its gear is not monitored.
          runbook: docs/deployment.md#gearwatchagentsilent

      # Frames rejected continuously (every 5-minute window for 10 minutes):
      # an agent misconfigured (framing, asset id) or a faulty sensor chain.
      - alert: GearwatchFramesRejected
        expr: asset_reason:gearwatch_frames_rejected:rate5m > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Frames from {{ $labels.asset }} rejected: {{ $labels.reason }}"
          description: >-
            gearwatch rejects frames from asset {{ $labels.asset }}
            with reason {{ $labels.reason }} ({{ $value | printf "%.3g" }} frames/s over 5 minutes,
            for more than 10 minutes). Rejected revolutions are not monitored.
          runbook: docs/deployment.md#gearwatchframesrejected

      # Learning not finished and not moving for 30 minutes, then 15 more:
      # the asset is not monitored at all until learning completes. Over
      # replicas: the progress of the replica furthest along, and moving on any
      # (the new owner of an asset carries its learning on; the old one's frozen
      # value is not "stuck").
      # The default channel of an asset wired with named channels only never
      # learns (it never gets a frame): the `unless` leaves it out.
      - alert: GearwatchAssetStuckLearning
        expr: |
          (
            max without (instance, pod, replica) (gearwatch_learning_progress_ratio) < 1
            and
            max without (instance, pod, replica) (changes(gearwatch_learning_progress_ratio[30m])) == 0
          )
          unless on (job, asset, channel)
          (
            sum without (instance, pod, replica) (gearwatch_revolutions_total) == 0
            and on (job, asset)
            count by (job, asset) (gearwatch_revolutions_total{channel!=""})
          )
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.asset }} stuck learning ({{ $labels.detector }})"
          description: >-
            Detector {{ $labels.detector }} on asset {{ $labels.asset }} has been at
            {{ $value | humanizePercentage }} of its learning period for more than 45 minutes;
            it decides nothing until learning completes.
          runbook: docs/deployment.md#gearwatchassetstucklearning

      # A detector raising in every 5-minute window for 10 minutes; one error
      # (a single bad revolution) does not alert.
      - alert: GearwatchDetectorErrors
        expr: sum without (instance, pod, replica) (rate(gearwatch_detector_errors_total[5m])) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Detector {{ $labels.detector }} failing on {{ $labels.asset }}"
          description: >-
            Detector {{ $labels.detector }} on asset {{ $labels.asset }} has kept raising
            for more than 10 minutes ({{ $value | printf "%.3g" }} errors/s over the last 5 minutes);
            its C_dd is not updated for the revolutions it fails on.
          runbook: docs/deployment.md#gearwatchdetectorerrors

      # The sensor-fault screen keeps clipped, flat or slipped revolutions from
      # the detectors; a fault that saturates the sensor would otherwise go quiet.
      - alert: GearwatchSensorFault
        expr: asset_kind:gearwatch_sensor_faults:rate5m > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Sensor fault on {{ $labels.asset }}: {{ $labels.kind }}"
          description: >-
            gearwatch keeps revolutions of asset {{ $labels.asset }}
            from its detectors for {{ $labels.kind }} ({{ $value | printf "%.3g" }} revolutions/s
            over 5 minutes, for more than 10 minutes). Check the sensor, its cable and
            amplifier range (clipping, flat_line) or the encoder (missed_pulse).
          runbook: docs/deployment.md#gearwatchsensorfault

      # Streams refused in every 5-minute window for 10 minutes (a single refusal,
      # such as an agent reconnecting before its dead connection was dropped,
      # does not alert): an agent that cannot get
      # in sends nothing, so neither GearwatchFramesRejected nor (for an asset
      # the server never had) GearwatchAgentSilent can fire. A mistyped asset
      # id under `unknown_assets: refuse` restarts its agent every few seconds,
      # unseen, without this. The reasons are a closed set, each at 0 from the
      # server's start, so the first refusal counts. `shutting_down` is not
      # among them: a draining server refuses by design.
      - alert: GearwatchStreamsRefused
        expr: rate(gearwatch_streams_refused_total[5m]) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "gearwatch server {{ $labels.instance }} refuses agent streams: {{ $labels.reason }}"
          description: >-
            The server at {{ $labels.instance }} has refused agent streams with reason
            {{ $labels.reason }} ({{ $value | printf "%.3g" }} refusals/s over 5 minutes,
            for more than 10 minutes). The refused agents send nothing: their assets are
            not monitored. The server log names the agent, its address and the assets.
          runbook: docs/deployment.md#gearwatchstreamsrefused

      # Per replica (`instance`): one replica down is an alert of its own, while
      # its assets move to the others and their alerts carry on unchanged.
      - alert: GearwatchServerDown
        expr: up{job="gearwatch"} == 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "gearwatch server {{ $labels.instance }} down"
          description: >-
            Prometheus has failed to scrape the gearwatch server at {{ $labels.instance }}
            for more than 2 minutes. No asset behind it is monitored.
          runbook: docs/deployment.md#gearwatchserverdown
