#!/usr/bin/env bash
# Installs everything icnn-mpc needs on a Debian or Ubuntu machine (or image), idempotently:
#   - the mosquitto MQTT broker (Debian package; the tests and the demo start their own instance),
#   - a virtual environment in .venv with the pinned packages of constraints.txt.
# This is the one install path: `make test`, `make quickstart` and the container image
# (Dockerfile) all run it.
#
# Usage: deploy/setup.sh [--dev] [--no-broker]
#   --dev        add the test and lint tools (the "dev" extra)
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

if [ "$broker" = yes ] && ! command -v mosquitto >/dev/null 2>&1 && [ ! -x /usr/sbin/mosquitto ]; then
  sudo_cmd=""
  if [ "$(id -u)" != 0 ]; then sudo_cmd="sudo"; fi
  echo "setup: installing mosquitto" >&2
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends mosquitto
fi

python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv" >&2
  "$python" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -c constraints.txt -e ".${extras}"
echo "setup: ready ($(.venv/bin/python --version), $(.venv/bin/python -c 'import torch; print("torch", torch.__version__)'))" >&2
