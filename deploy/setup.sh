#!/usr/bin/env bash
# Installs everything icnn-mpc needs on a Debian or Ubuntu machine (or image), idempotently:
#   - the mosquitto MQTT broker (Debian package; the tests and the demo start their own instance),
#   - a virtual environment in .venv with the pinned packages of constraints.txt: the serving
#     packages and, unless --serve-only, the "train" extra (torch, CPU build, and matplotlib),
#     which train, cv, experiment, quickstart and the demo need,
#   - with --dev, the "dev" extra (test and lint tools, training included), Debian's chromium
#     and chromium-driver (the dashboard's browser test) and, where no Docker engine is
#     installed, Debian's docker.io and debootstrap (the container test, tests/test_container.py).
# This is the one install path: `make test`, `make quickstart` and the container images
# (Dockerfile) all run it.
#
# Usage: deploy/setup.sh [--dev] [--serve-only] [--no-broker] [--deps-only] [--no-deps]
#   --dev         add the test and lint tools (the "dev" extra), Chromium, Docker and debootstrap
#   --serve-only  no "train" extra: what `icnn-mpc serve` needs, no torch (the serving image)
#   --no-broker   skip mosquitto (the container image: the broker is a container of its own)
#   --deps-only   install the pinned packages but not the project (the image's cached layer)
#   --no-deps     install the project alone, its packages already there (the image's code layer)
set -euo pipefail
cd "$(dirname "$0")/.."

usage() { sed -n 's/^# \{0,1\}//; /^Usage:/,/^  --no-deps/p' "$0"; }

dev=no
serve_only=no
broker=yes
deps=yes
project=yes
for arg in "$@"; do
  case "$arg" in
    --dev) dev=yes ;;
    --serve-only) serve_only=yes ;;
    --no-broker) broker=no ;;
    --deps-only) project=no ;;
    --no-deps) deps=no ;;
    -h|--help) usage; exit 0 ;;
    *) echo "setup: unknown option '$arg'" >&2; usage >&2; exit 2 ;;
  esac
done
if [ "$dev" = yes ] && [ "$serve_only" = yes ]; then
  echo "setup: --dev and --serve-only exclude each other (the tests train models: torch)" >&2
  exit 2
fi
if [ "$deps" = no ] && [ "$project" = no ]; then
  echo "setup: --deps-only and --no-deps exclude each other" >&2
  exit 2
fi
extras=""
if [ "$dev" = yes ]; then extras="dev"; elif [ "$serve_only" = no ]; then extras="train"; fi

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

if [ "$dev" = yes ]; then
  # The dashboard's end-to-end test (tests/test_dashboard.py) drives Debian's chromium through
  # its chromedriver; the container test (tests/test_container.py) builds a Debian base image
  # with debootstrap and runs the compose file on a Docker engine. Each skips, saying so, where
  # what it needs is missing. docker.io only where no engine is installed at all: it would
  # replace Docker's own packages (docker-ce, containerd.io).
  wanted=()
  if ! { command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; }; then
    wanted+=(chromium chromium-driver)
  fi
  if ! command -v dockerd >/dev/null 2>&1 && [ ! -x /usr/sbin/dockerd ]; then
    wanted+=(docker.io)
  fi
  if ! command -v debootstrap >/dev/null 2>&1 && [ ! -x /usr/sbin/debootstrap ]; then
    wanted+=(debootstrap)
  fi
  if [ "${#wanted[@]}" -gt 0 ]; then
    if command -v apt-get >/dev/null 2>&1; then
      apt_install "${wanted[@]}"
    else
      echo "setup: no apt-get: install ${wanted[*]} yourself for the browser and container tests" >&2
    fi
  fi
fi

python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv" >&2
  "$python" -m venv .venv
fi
pip=(.venv/bin/python -m pip install -q --disable-pip-version-check)

if [ "$deps" = yes ] && [ "$project" = no ]; then
  # The project's requirements (with the extras, "icnn-mpc[train]" inside "dev" followed) as a
  # requirements file: the packages without the project, so that a change of the code does not
  # install them again (the image's layers).
  requirements=$(mktemp)
  trap 'rm -f "$requirements"' EXIT
  .venv/bin/python - "$extras" > "$requirements" <<'EOF'
import re
import sys
import tomllib

with open("pyproject.toml", "rb") as f:
    project = tomllib.load(f)["project"]
self_ref = re.compile(re.escape(project["name"]) + r"\[([^\]]+)\]")


def expand(requirements, seen):
    for requirement in requirements:
        match = self_ref.fullmatch(requirement.strip())
        if match is None:
            yield requirement
            continue
        for extra in (e.strip() for e in match[1].split(",")):
            if extra not in seen:
                seen.add(extra)
                yield from expand(project["optional-dependencies"][extra], seen)


wanted = list(project["dependencies"])
extra = sys.argv[1]
if extra:
    wanted += expand(project["optional-dependencies"][extra], {extra})
print("\n".join(dict.fromkeys(wanted)))
EOF
  "${pip[@]}" -c constraints.txt -r "$requirements"
elif [ "$deps" = yes ]; then
  "${pip[@]}" -c constraints.txt -e ".${extras:+[$extras]}"
else
  # the packages are there (--deps-only before): the project alone, offline; setuptools, its
  # build backend, is one of them (osqp needs it at run time)
  "${pip[@]}" --no-deps --no-build-isolation --no-index -e .
fi

torch=$(.venv/bin/python -c 'import importlib.util as u; import sys
if u.find_spec("torch") is None:
    print("no torch")
else:
    import torch; print("torch", torch.__version__)')
echo "setup: ready ($(.venv/bin/python --version), $torch)" >&2
