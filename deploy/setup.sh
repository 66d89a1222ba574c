#!/usr/bin/env bash
# Installs everything icnn-mpc needs on a Debian or Ubuntu machine (or image), idempotently:
#   - the mosquitto MQTT broker (Debian package; the tests and the demo start their own instance),
#   - a virtual environment in .venv with the pinned packages of constraints.txt,
#   - with --dev, Debian's chromium and chromium-driver (the dashboard's browser test drives them).
# This is the one install path: `make test`, `make quickstart` and the container image
# (Dockerfile) all run it.
#
# Usage: deploy/setup.sh [--dev] [--no-broker]
#   --dev        add the test and lint tools (the "dev" extra) and headless Chromium
#   --no-broker  skip mosquitto (the container image: the broker is a container of its own)
set -euo pipefail
cd "$(dirname "$0")/.."

usage() { sed -n 's/^# \{0,1\}//; /^Usage:/,/^  --no-broker/p' "$0"; }

extras=""
broker=yes
for arg in "$@"; do
  case "$arg" in
    --dev) extras="[dev]" ;;
    --no-broker) broker=no ;;
    -h|--help) usage; exit 0 ;;
    *) echo "setup: unknown option '$arg'" >&2; usage >&2; exit 2 ;;
  esac
done

apt_updated=no
apt_install() {
  local sudo_cmd=""
  if [ "$(id -u)" != 0 ]; then sudo_cmd="sudo"; fi
  echo "setup: installing $*" >&2
  if [ "$apt_updated" = no ]; then $sudo_cmd apt-get update -qq; apt_updated=yes; fi
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "$@"
}

if [ "$broker" = yes ] && ! command -v mosquitto >/dev/null 2>&1 && [ ! -x /usr/sbin/mosquitto ]; then
  apt_install mosquitto
fi

# The dashboard's end-to-end test (tests/test_dashboard.py) drives Debian's chromium through its
# chromedriver; it skips, saying so, where they are missing.
if [ -n "$extras" ] && ! { command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; }; then
  if command -v apt-get >/dev/null 2>&1; then
    apt_install chromium chromium-driver
  else
    echo "setup: no apt-get: install chromium and its chromedriver yourself for the dashboard's browser test" >&2
  fi
fi

python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv" >&2
  "$python" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -c constraints.txt -e ".${extras}"
echo "setup: ready ($(.venv/bin/python --version), $(.venv/bin/python -c 'import torch; print("torch", torch.__version__)'))" >&2
