# gearwatch-agent configuration: one agent streams one asset (gearbox) to a server.
#   gearwatch-agent --config configs/agent.example.yaml
# Options on the command line override these keys (see gearwatch-agent --help).

# The server's gRPC address (HOST:PORT, or a gRPC target such as unix:/run/gw.sock).
server: localhost:50051

# The asset id: 1-128 letters, digits and ._:- (it becomes the `asset` metric label).
asset: gearbox-1

# Names this agent in the server's log (host name, unit serial). Optional.
agent_id: edge-01

# Where revolutions come from. `type` picks the source; the other keys are its own.
source:
  type: simulator
  # Simulated days pass with the revolutions produced: 2000 revolutions per day
  # runs a 12-day life in 24,000 revolutions.
  revolutions_per_day: 2000
  # Revolutions per second: `realtime` (framing.rpm / 60), `max` (as fast as the
  # server acknowledges) or a number.
  rate: max
  # The simulated gearbox develops a tooth spall on this day (null: healthy for ever).
  spall_onset_day: 6.0
  seed: 0
  # Stop after this many revolutions (omit to run until stopped).
  max_revolutions: 24000

# A recording replayed instead (same loaders and framing as `gearwatch replay`):
# source:
#   type: file            # or `tacho`, which also needs tacho_channel
#   paths: [runs/day01.npy, runs/day02.npy]
#   channel: 0            # 0-based vibration column
#   tacho_channel: 1      # 0-based once-per-revolution pulse column (tacho framing)
#   rate: realtime        # pace at the shaft speed; `max` as fast as acknowledged

# Or any program's stream: interleaved little-endian float32 frames (docs/acquisition.md).
# source:
#   type: stdin           # or `pipe`, with path: a named pipe to read or a UNIX socket
#   path: /run/gearwatch/daq.fifo   # (pipe only)
#   channels: 2           # values per sampling instant
#   channel: 0            # 0-based vibration channel; a list ([0, 3]) for several
#                         # sensors of the asset (channels ch0, ch3), or name them:
#   vibration_channels:   # (instead of channel) one frame each per revolution, all cut
#     - {name: drive_end, column: 0}   # at the same boundaries; the server runs a
#     - {name: nde, column: 3}         # pipeline per channel (label channel="nde")
#   load_channel: 2       # 0-based load channel: each revolution's mean is sent as its load
#   tacho_channel: 1      # 0-based pulse channel (needs framing.fs); omit for encoder-
#                         # clocked samples (every samples_per_rev one revolution)
#   tacho_level: 2.5      # the pulse's rising-edge level (default: from its first 2 s)
#   mesh_teeth: 20        # no tacho: estimate the speed from this gear's mesh line
#                         # (needs framing.fs and framing.rpm; searched within rpm ± 25 %)

# A sound card or USB IEPE interface through PortAudio (pip install 'gearwatch[sounddevice]').
# source:
#   type: soundcard
#   device: null          # a PortAudio device index or part of its name (python -m sounddevice)
#   channels: 2
#   channel: 0
#   tacho_channel: 1      # or omit, with framing.rpm (and mesh_teeth to estimate the speed)
#   load_channel: 2       # (with channels: 3) each revolution's mean is sent as its load
#   ring_seconds: 10      # samples held between the device and the sender; overruns are gaps
# (framing.fs is the rate the device is opened at)

# An NI-DAQmx task clocked by the encoder (pip install 'gearwatch[nidaqmx]', NI's driver);
# docs/acquisition.md has the wiring and the internal-clock + counter-tacho variant.
# source:
#   type: nidaqmx
#   physical_channels: [cDAQ1Mod1/ai0]
#   clock: encoder                # one sample per encoder pulse: samples_per_rev = pulses/rev
#   clock_terminal: /cDAQ1/PFI0
#   index_terminal: /cDAQ1/PFI1   # the Z pulse: every (re)start at the same angle
#   max_rate: 50000               # highest pulse rate, Hz
#   iepe_current_ma: 2            # 0: no excitation
#   coupling: ac
#   sensitivity_mv_per_g: 100     # samples in g (omit: volts)
#   range: 50                     # ± g
#   load_channel: cDAQ1Mod2/ai0   # one more input (±load_range V, DC): its mean a revolution
#   load_range: 10

# How revolutions are cut. Angular data needs only samples_per_rev; time-sampled
# data also its rate fs (Hz) and either a constant rpm or a tacho channel.
framing:
  samples_per_rev: 1200
  fs: null
  rpm: 1000

# Revolutions per message, and how long (seconds) a revolution may wait for its
# batch to fill. Batching divides gRPC's per-message cost.
batch:
  revolutions: 16
  max_latency_seconds: 0.5

# Unacknowledged revolutions kept in memory (about 4.8 kB each at 1200 samples).
# When full, the source is paused until the server acknowledges (nothing is dropped).
buffer:
  max_revolutions: 4096

# A live sensor cannot be paused: keep unacknowledged revolutions on disk instead,
# so a crash, a reboot or a long outage loses nothing (docs/delivery.md). When the
# disk buffer is full its oldest revolutions give way, counted by the server in
# gearwatch_frames_dropped_total{reason="buffer_full"}. `type` defaults to disk
# when a path is given.
# buffer:
#   type: disk
#   path: /var/lib/gearwatch-agent/gearbox-1   # one folder per agent
#   max_bytes: 268435456                       # 256 MiB, about 52,000 revolutions
#   fsync: batch                               # always | batch | never

# How long (seconds) the server may stay unreachable, at start or later, before the
# agent gives up with exit status 3. null retries for ever.
connect_timeout_seconds: 30

# Seconds between summary lines in the log, and between two lines of rejected
# frames of one reason.
summary_interval_seconds: 60

# Behind a load balancer (HAProxy, nginx): with nothing sent for this many
# seconds the agent sends an empty batch, so the proxy's idle timeout (HAProxy's
# `timeout client` / `timeout server`, 50 s in its example configuration) never
# cuts a quiet stream. Keep it well below the proxy's timeouts. null: never.
heartbeat_seconds: 10

# A stream whose oldest batch or heartbeat has waited this long for the server's
# acknowledgement is given up: the agent reconnects and resends what the server
# did not commit (a replica that hung behind a proxy keeps the stream open but
# acknowledges nothing). Keep it above the server's worst batch: 6 times its 5 s
# detector deadline by default. null: wait for ever.
ack_timeout_seconds: 30

# TLS to the server (example; absent: plaintext). `ca` is the CA the server's
# certificate must chain to (absent: the system's roots; `tls: {}` for those
# alone); `cert` and `key` are this agent's certificate for a server that
# requires mutual TLS; `server_name` is the name to check the server's
# certificate for, when `server` is an address it does not name. Relative
# paths are relative to the working directory. See docs/security.md.
# tls:
#   ca: /etc/gearwatch/tls/ca.crt
#   cert: /etc/gearwatch/tls/edge-01.crt
#   key: /etc/gearwatch/tls/edge-01.key
#   server_name: gearwatch.example.com

# A bearer token (`gearwatch token --out FILE`), sent on every call. Needs tls:
# a token must not cross the network in clear text. Keep the file mode 0600.
# token_file: /etc/gearwatch/edge-01.token
