# /etc/gearwatch/server.yaml for the systemd deployment
# (gearwatch-server --config /etc/gearwatch/server.yaml).
#
# Only what a deployment usually sets; configs/server.example.yaml documents
# every key and its default. Unknown keys are errors. See docs/deployment.md.

# Where the agents connect. 127.0.0.1 accepts agents on this machine only;
# "0.0.0.0:50051" (or "[::]:50051") accepts them from the network: firewall it.
grpc:
  listen: "127.0.0.1:50051"

# The Prometheus endpoint (/metrics), the target of the scrape config.
metrics:
  listen: "127.0.0.1:9109"

# Learned baselines and sequence numbers, kept across restarts so a restart
# does not learn again on a machine that may be damaged by then. Inside the
# units' StateDirectory, the only path they may write.
state:
  path: /var/lib/gearwatch/state.sqlite

# Only the assets listed below are served; frames from any other asset id are
# refused at its Hello, so a mistyped agent config shows up as
# GearwatchStreamsRefused (gearwatch_streams_refused_total{reason="unknown_asset"})
# instead of as a new, unwatched asset.
unknown_assets: refuse

# The detectors every asset runs and its healthy learning period
# (docs/deployment.md, "Choosing f_m and the learning period").
default_pipeline:
  learn_revolutions: 50
  detectors:
    - optimal_filter
    # or, with the paper's fixed f_m instead of max/mean of the learning scores:
    # - {name: optimal_filter, plugin: optimal_filter, params: {fm: 1.21}}
    # the fused TSA gear indicators (README, "Gear diagnostics"); the shipped
    # GearToothFault pages on it as on the optimal filter
    - gear_health
    # the paper's baselines kurtosis and cepstrum are for comparison (gearwatch
    # compare); list them here to run them live

# One entry per gearbox, named like its agent (gearwatch-agent@ASSET). An empty
# entry runs default_pipeline; keys given override it for that asset.
assets:
  gearbox-01:
  gearbox-02:
    learn_revolutions: 2000
