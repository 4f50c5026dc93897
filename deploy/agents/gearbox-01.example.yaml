# Agent configuration for one gearbox: install as
# /etc/gearwatch/agents/gearbox-01.yaml (the file name is the systemd instance,
# `gearwatch-agent@gearbox-01`) and keep `asset` equal to it.
# See docs/deployment.md, "Deploying agents, one per gearbox".

# The gearwatch server's gRPC address (HOST:PORT).
server: 127.0.0.1:50051

# The asset id: the `asset` label of every metric and alert. It must be listed
# under `assets` in the server's configuration (else its frames are rejected
# with reason unknown_asset).
asset: gearbox-01

# Where revolutions come from, `type` and that type's options:
#   simulator  a simulated gearbox, to try a deployment out
#              (rate: realtime paces it like the real machine)
#   file       recordings replayed: {type: file, paths: [...], channel: 0}
#   tacho      recordings with a tachometer channel, resampled to angle:
#              {type: tacho, paths: [...], channel: 0, tacho_channel: 1}
source:
  type: simulator
  rate: realtime
  seed: 1
  spall_onset_day: null   # healthy; a number grows a tooth spall from that day on

# Angular framing: samples per pinion revolution, and for time-sampled data
# the sampling rate fs (Hz) and the shaft speed (rpm). 1200 samples per
# revolution at 1000 rpm is 20 kHz, the paper's bench. Leave fs or rpm out
# when the recording states its rate or a tacho channel gives the speed.
framing:
  samples_per_rev: 1200
  fs: 20000
  rpm: 1000

# Revolutions per message, and the longest the oldest one waits to be sent.
batch:
  revolutions: 16
  max_latency_seconds: 0.5

# Revolutions kept until the server acknowledges them (a network outage), on
# disk so that a crash or a power cut loses nothing: the folder systemd gives
# the instance (StateDirectory=gearwatch-agent/%i). When full (256 MiB, about
# 50 minutes of outage at 1000 rpm) the oldest revolutions give way, counted by
# the server in gearwatch_frames_dropped_total. fsync: batch forces the buffer
# to disk before each batch leaves (docs/delivery.md).
buffer:
  type: disk
  path: /var/lib/gearwatch-agent/gearbox-01
  max_bytes: 268435456
  fsync: batch

# Give up after this long without the server (seconds); null retries for ever,
# which is what an edge agent under systemd should do.
connect_timeout_seconds: null
