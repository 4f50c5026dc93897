# gearwatch server configuration (gearwatch-server --config FILE).
#
# Every key is optional; the values shown are the defaults unless marked
# "example". Unknown keys are errors, so a typo cannot be silently ignored.
# Command-line flags win over this file:
#   --grpc-listen HOST:PORT   --metrics-listen HOST:PORT   --state PATH
#
# Addresses are HOST:PORT; write IPv6 hosts in brackets ("[::1]:50051",
# "[::]:50051" for every interface). Port 0 lets the system pick a free port.

# The gRPC port the edge agents connect to.
grpc:
  # Address to listen on. 127.0.0.1 accepts local agents only; use 0.0.0.0
  # (or [::]) to accept agents from the network.
  listen: "127.0.0.1:50051"
  # Threads serving RPCs (at least 5). Each open agent stream holds one for
  # its life, and 4 are kept back so health checks and admin calls still
  # answer when every stream slot is taken.
  max_workers: 64
  # Concurrent agent streams; an agent beyond the limit gets
  # RESOURCE_EXHAUSTED at once. 1 to max_workers - 4; left out (or null),
  # it is max_workers - 4.
  max_streams: null
  # Largest message accepted or sent, in bytes (at least 1024). 16 MiB holds
  # a batch of 16 revolutions of 262,144 float32 samples.
  max_message_bytes: 16777216

# The Prometheus endpoint: /metrics, and a landing page at /.
metrics:
  listen: "127.0.0.1:9109"

# The state store: each asset's learned baselines and last committed
# sequence number, so a restart resumes monitoring without re-learning.
state:
  # SQLite file (created with its folder if missing). A relative path is
  # relative to the folder of this file; without a config file the default
  # is gearwatch-state.sqlite in the current directory, and a relative
  # --state is relative to the current directory.
  path: gearwatch-state.sqlite

# What to do with an asset not listed under `assets`:
#   accept  - serve it with `default_pipeline`
#   refuse  - reject its frames with reason unknown_asset
unknown_assets: accept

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
  detectors:
    - optimal_filter
    - kurtosis
    - cepstrum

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
