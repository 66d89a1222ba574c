# The simulated room, in the place of the building's gateway and weather source, on the topic
# base of the example configuration's room: a whole site on one machine.
#
#   docker compose -f docker-compose.yml -f deploy/compose.sim.yml up
#
# and for a faster shared simulated clock add deploy/compose.fast.yml as a third -f (see
# deploy/README.md). The broker gets the simulated room's password (user simroom) only from
# this file: `docker compose up -d` with docker-compose.yml alone, the real site, starts the
# broker again without it, so a simulated room still running is refused, and compose names it
# an orphan container (remove it with `docker compose down --remove-orphans` or
# `up -d --remove-orphans`).
x-logging: &logging
  driver: json-file
  options:
    max-size: "10m"
    max-file: "5"

services:
  mosquitto:
    secrets:
      - mqtt_simroom_password

  sim-room:
    build:
      context: .
      dockerfile: Dockerfile
    image: icnn-mpc:latest
    command: ["sim-room", "--host", "mosquitto", "--port", "1883",
              "--base", "icnn-mpc/nest/bedroom-1", "--username", "simroom"]
    environment:
      ICNN_MPC_MQTT_PASSWORD_FILE: /run/secrets/mqtt_simroom_password
    secrets:
      - mqtt_simroom_password
    depends_on:
      mosquitto:
        condition: service_healthy
    healthcheck:
      disable: true  # no API: the image's /health check does not apply
    restart: unless-stopped
    mem_limit: 256m
    cpus: 0.5
    logging: *logging

secrets:
  mqtt_simroom_password:
    file: ${SECRETS_DIR:-./secrets}/mqtt_simroom_password
