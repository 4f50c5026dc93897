#!/usr/bin/env bash
# The test command: sets up what the tests need, then lint, types, wire
# contract drift, and the test suite. Safe to run on a fresh machine.
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '\n== %s\n' "$*"; }

log "install gearwatch with its development extras"
python -m pip install --quiet --disable-pip-version-check -e '.[dev]'

# Real Prometheus, Alertmanager and promtool for the rule and integration tests, and
# PostgreSQL for the shared state store's tests (a throwaway cluster per run), and
# HAProxy for the agent-behind-a-balancer tests.
if ! command -v promtool >/dev/null || ! command -v prometheus-alertmanager >/dev/null \
  || ! compgen -G '/usr/lib/postgresql/*/bin/initdb' >/dev/null || ! command -v haproxy >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    log "install Debian's prometheus, prometheus-alertmanager, postgresql and haproxy"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      prometheus prometheus-alertmanager postgresql haproxy >/dev/null
  else
    echo "promtool/prometheus-alertmanager/postgresql/haproxy missing and not root: their tests will skip" >&2
  fi
fi

# JACK (dummy backend) and PortAudio for the sound-card source's real-stream test.
if ! command -v jackd >/dev/null || ! ldconfig -p | grep -q libportaudio.so.2; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    log "install Debian's jackd2 and libportaudio2"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      jackd2 libportaudio2 >/dev/null
  else
    echo "jackd/libportaudio2 missing and not root: the sound-card test will skip" >&2
  fi
fi

# Chromium (headless) for the status page's browser test.
if ! command -v chromium >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    log "install Debian's chromium"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      chromium fonts-dejavu-core >/dev/null
  else
    echo "chromium missing and not root: the status page's browser test will skip" >&2
  fi
fi

log "ruff"
ruff check .
ruff format --check .

log "mypy (strict)"
bash tests/typecheck.sh

log "wire contract: generated code matches proto/"
bash proto/generate.sh --check

log "pytest"
python -m pytest "$@"
