#!/bin/sh
# The broker container's health check (docker-compose.yml): the controller user logs in and
# reads the broker's retained uptime, so a healthy broker is one that accepts the controller.
# The password is never an argument (the host's process list shows every container's command
# lines): mosquitto_sub reads it from its options file, $XDG_CONFIG_HOME/mosquitto_sub, one
# option per line, here in a directory private to this check and removed after it. printf is
# the shell's own, no process of its own.
set -eu
umask 077
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
password=$(cat /run/secrets/mqtt_controller_password)
printf -- '-u controller\n-P %s\n' "$password" > "$dir/mosquitto_sub"
XDG_CONFIG_HOME=$dir mosquitto_sub -h 127.0.0.1 -p 1883 \
  -t '$SYS/broker/uptime' -C 1 -W 5 >/dev/null
