# gearwatch server configuration (gearwatch-server --config FILE).
#
# Every key is optional; the values shown are the defaults unless marked
# "example". Unknown keys are errors, so a typo cannot be silently ignored.
# Command-line flags win over this file:
#   --grpc-listen HOST:PORT   --metrics-listen HOST:PORT   --state PATH|URL
#
# Addresses are HOST:PORT; write IPv6 hosts in brackets ("[::1]:50051",
# "[::]:50051" for every interface). Port 0 lets the system pick a free port.

# The gRPC port the edge agents connect to.
grpc:
  # Address to listen on. 127.0.0.1 accepts local agents only; use 0.0.0.0
  # (or [::]) to accept agents from the network.
  listen: "127.0.0.1:50051"
  # Concurrent agent streams; an agent beyond the limit gets
  # RESOURCE_EXHAUSTED at once (counted too_many_streams). A stream holds no
  # thread (the server is grpc.aio): the budget is memory, about 46 kB
  # of server RSS per open stream, so the default 2,000 is about 92 MB.
  # 1 to admission.max_assets (every admitted stream holds an asset of its
  # own); left out (or null), it is admission.max_assets.
  # (grpc.max_workers, the thread count of earlier versions, is still read
  # but ignored, with a warning.)
  max_streams: null
  # Largest message accepted or sent, in bytes (at least 1024). 16 MiB holds
  # a batch of 16 revolutions of 262,144 float32 samples.
  max_message_bytes: 16777216
  # Seconds a new stream may take to send its Hello before it is ended
  # (DEADLINE_EXCEEDED) and its slot freed; 0.1 to 3600.
  hello_timeout_seconds: 10.0

# The Prometheus endpoint: /metrics, and a landing page at /.
metrics:
  listen: "127.0.0.1:9109"
  # HTTPS instead of HTTP (example; absent or null: plain HTTP). With
  # client_ca, scrapers must present a certificate from that CA.
  # tls:
  #   cert: /etc/gearwatch/tls/server.crt
  #   key: /etc/gearwatch/tls/server.key
  #   client_ca: /etc/gearwatch/tls/ca.crt

# Security of the gRPC port (example; see docs/security.md). Absent: plaintext
# and no authentication, for a loopback or an otherwise closed network.
# Relative paths are relative to the folder of this file.
#
# tls: the server's certificate and key. With client_ca, every client must
# present a certificate signed by that CA (mutual TLS); it is refused in the
# handshake otherwise.
# tls:
#   cert: /etc/gearwatch/tls/server.crt
#   key: /etc/gearwatch/tls/server.key
#   client_ca: /etc/gearwatch/tls/ca.crt
#
# auth: who may do what (needs tls). An identity is proved by a bearer token
# (`gearwatch token`; the server keeps only its SHA-256) or by a client
# certificate whose subject CN or a SAN is the identity (needs tls.client_ca).
# `assets` lists the asset ids (or * and ? patterns, quoted) it may stream:
# PERMISSION_DENIED for any other. `admin: true` allows `gearwatch status`
# and `gearwatch relearn`. No or a wrong token, or a certificate of no listed
# identity: UNAUTHENTICATED.
# auth:
#   tokens:
#     - identity: edge-01
#       token_sha256: "<64 hex digits printed by gearwatch token>"
#       assets: [gearbox-01]
#     - identity: ops
#       token_file: /etc/gearwatch/tokens/ops.token   # hashed when read
#       admin: true
#   certificates:
#     - identity: edge-02
#       assets: [gearbox-02, "line-2-*"]

# The state store: each asset's learned baselines and last committed
# sequence number, so a restart resumes monitoring without re-learning.
state:
  # SQLite file (created with its folder if missing). A relative path is
  # relative to the folder of this file; without a config file the default
  # is gearwatch-state.sqlite in the current directory, and a relative
  # --state is relative to the current directory.
  path: gearwatch-state.sqlite
  # url: postgresql://gearwatch@db.plant.example/gearwatch   # instead of path: a database replicas share (docs/scale-out.md)
  # audit_path: /var/lib/gearwatch/audit.sqlite  # with url: this replica's own audit trail (default ./gearwatch-audit.sqlite)

# What to do with an asset not listed under `assets`:
#   accept  - serve it with `default_pipeline`
#   refuse  - reject its frames with reason unknown_asset
unknown_assets: accept

# How many assets the server holds, and how many new ones each authenticated
# identity (an agent box or gateway) may create. A Hello alone creates
# nothing: an asset counts once it has committed a frame or a gap. A stream
# over either cap is refused RESOURCE_EXHAUSTED and counted in
# gearwatch_streams_refused_total{reason="too_many_assets"|"identity_asset_limit"}.
# 2,000 assets make a 5.3 MB scrape rendered in 0.27 s (docs/security.md).
admission:
  max_assets: 2000
  max_assets_per_identity: 100

# What one asset may cost; the longest revolution the server accepts is
# derived from it (docs/security.md, "Resource model"): the default pipeline
# keeps about 560 bytes and stores about 395 bytes a sample, so 42,390
# samples a revolution at these defaults.
asset_budget:
  memory_bytes: 67108864   # 64 MiB kept by its pipeline
  state_bytes: 16777216    # 16 MiB of stored record
  # max_samples_per_rev: 100000   # instead of the derived length

# The pipeline of every asset without its own entry. Same layout as
# `gearwatch replay --config`, so an offline replay computes the same thing.
default_pipeline:
  # Healthy revolutions each detector learns on before it monitors.
  learn_revolutions: 50
  # Detectors, in order. An entry is a registered detector name (default
  # parameters) or a mapping:
  #   name:   instance name, the `detector` metric label (default: plugin)
  #   plugin: registered detector name (`gearwatch plugins` lists them)
  #   params: the detector's parameters
  # gear_health (the fused gear indicators; README, "Gear diagnostics")
  # reads the tooth count of the monitored gear from its first learning
  # window (teeth: auto; without a clear mesh it runs the indicators that need
  # none, and logs which); give the count where you know it:
  #   - {plugin: gear_health, params: {teeth: 20}}
  # The shipped GearToothFault alert pages on optimal_filter and gear_health.
  detectors:
    - optimal_filter
    - gear_health
    # The paper's baselines, for comparison only (the shipped rules never page on
    # them; the two cost as much again per revolution as the two above, and the
    # cepstrum commits a 3-revolution window with every batch): list them to run them.
    #   - kurtosis
    #   - cepstrum
  # Sensor-fault checks, run on every revolution before the detectors. A
  # revolution they flag (clipped, a flat line, a missed encoder pulse) is
  # neither learned nor scored, so it cannot shift a baseline or raise C_dd;
  # it is counted in gearwatch_sensor_faults_total{asset,kind}. `false` turns
  # the checks off. The reasons for each default are in
  # gearwatch/server/sensor_faults.py.
  sensor_faults:
    # Clipped: this share of the samples (at least clip_min_samples) on the
    # revolution's maximum or minimum, beyond the one sample each extreme has.
    clip_fraction: 0.01
    clip_min_samples: 3
    # Flat line: a constant revolution, or a run of identical samples this
    # long (share of the revolution, at least flat_min_run samples).
    flat_run_fraction: 0.05
    flat_min_run: 8
    # "The same value": within this share of the revolution's range.
    tolerance: 1.0e-6
    # Revolutions spanning fewer converter steps are too coarse to tell a
    # rail from a peak: only the constant-revolution check applies to them.
    min_levels: 1024
    # Missed (or extra) encoder pulse: a jump of the revolution's lag against
    # the healthy synchronous average. It calibrates itself on the learning
    # period and turns itself off (with a log line) when the lag is too noisy
    # to see a one-sample jump.
    missed_pulse: true
    pulse_window: 3
    pulse_max_noise: 0.1
    pulse_min_calibration: 10
    # The agents sample on the encoder's pulses (true order sampling). Set it
    # false for assets whose agents resample time-sampled input (a tacho or a
    # sound card): their lag jitters by design, so the missed-pulse check is
    # off from the start, with one log line, instead of warning per asset.
    encoder_clocked: true

# Assets with their own pipeline (example). An asset id is 1-128 letters,
# digits and ._:- starting with a letter or digit; quote ids YAML would read
# as numbers ("0042"). Keys an entry leaves out come from default_pipeline;
# an empty entry (`gearbox-03:`) runs the default pipeline, and is accepted
# even with `unknown_assets: refuse`.
assets:
  gearbox-01:
    learn_revolutions: 100
  gearbox-02:
    detectors:
      - optimal_filter
      - name: optimal_filter_relative
        plugin: optimal_filter
        params: {relative: true}
  gearbox-03:

# Detector work runs on a bounded pool; a detector that overruns its deadline
# on a batch is quarantined for that asset (logged once, counted in
# gearwatch_detector_errors_total) and the batch is acknowledged without it.
# workers: null is one per CPU core.
detector_work:
  workers: null
  deadline_seconds: 5.0
