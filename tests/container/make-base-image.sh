#!/bin/sh
# Makes the container test's base image, in place of python:3.11-slim where no registry can be
# reached: a minimal Debian bookworm root file system (debootstrap --variant=minbase) with
# python3 (3.11) and python3-venv, imported into the Docker engine as IMAGE. Docs, manual
# pages, translations and apt's caches are left out, as in Debian's slim images. Needs root
# and debootstrap (deploy/setup.sh --dev installs it); about two minutes, once: the test
# skips this where IMAGE exists.
#
# Usage: make-base-image.sh IMAGE [MIRROR]   (MIRROR: default http://deb.debian.org/debian)
set -eu
if [ "$#" -lt 1 ] || [ "$#" -gt 2 ]; then
  echo "usage: make-base-image.sh IMAGE [MIRROR]" >&2
  exit 2
fi
image=$1
mirror=${2:-http://deb.debian.org/debian}
debootstrap=$(command -v debootstrap || echo /usr/sbin/debootstrap)

root=$(mktemp -d "${TMPDIR:-/var/tmp}/icnn-mpc-base.XXXXXX")
trap 'rm -rf "$root"' EXIT
"$debootstrap" --variant=minbase --include=python3,python3-venv bookworm "$root" "$mirror" \
  > "$root.log" 2>&1 || { tail -20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
rm -f "$root.log"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* \
       "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/locale/*
tar -C "$root" -c . | docker import - "$image" >/dev/null
echo "make-base-image: $image ($(chroot "$root" python3 --version))" >&2
