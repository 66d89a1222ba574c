#!/bin/sh
# The broker container's health check (docker-compose.yml): the controller user logs in and
# reads the broker's retained uptime, so a healthy broker is one that accepts the controller.
# The password stays inside this container (mosquitto_sub takes it only as an argument).
set -eu
exec mosquitto_sub -h 127.0.0.1 -p 1883 -u controller \
  -P "$(cat /run/secrets/mqtt_controller_password)" \
  -t '$SYS/broker/uptime' -C 1 -W 5 >/dev/null
