# A whole icnn-mpc site: the broker and the controller. Usage, secrets, users: deploy/README.md.
#
#   deploy/make-secrets.sh                                            # once: ./secrets/
#   docker compose up -d                                              # a real site
#   docker compose -f docker-compose.yml -f deploy/compose.sim.yml up # + the simulated room
#
# The simulated room is in deploy/compose.sim.yml, not here: this file alone gives the broker
# no password for it, so a simulated room left running from a trial cannot feed a real site
# (see deploy/README.md, "Going live").
#
# Variables (in .env or the shell; listed in .env.example) choose the configuration file,
# where secrets are read from, on which host addresses the ports are published and the
# broker's image.
name: icnn-mpc

# Every service's log: Docker's json-file, rotated (at most 5 x 10 MB per container).
x-logging: &logging
  driver: json-file
  options:
    max-size: "10m"
    max-file: "5"

# One image for the controller and the simulated room, built from the Dockerfile (the serving
# variant: no torch).
x-icnn-mpc-image: &icnn-mpc-image
  build:
    context: .
    dockerfile: Dockerfile
  image: icnn-mpc:latest

services:
  mosquitto:
    image: ${MOSQUITTO_IMAGE:-eclipse-mosquitto:2}
    # the password file from the secrets, then mosquitto (deploy/mosquitto/entrypoint.sh), in
    # place of the image's entry point (its chown -R fails on the read-only configuration)
    entrypoint: ["sh", "/mosquitto/config/entrypoint.sh"]
    volumes:
      - type: bind
        source: ./deploy/mosquitto
        target: /mosquitto/config
        read_only: true
        bind:
          create_host_path: false
      - mosquitto-data:/mosquitto/data
      # the image's other VOLUME (eclipse-mosquitto: /mosquitto/log): the log goes to stderr,
      # and a mount here keeps Docker from leaving an anonymous volume behind every container
      - type: tmpfs
        target: /mosquitto/log
        tmpfs:
          size: 1048576
    secrets:
      - mqtt_controller_password
      - mqtt_gateway_password
      - mqtt_weather_password
    ports:
      # the building's gateway and weather source connect here; loopback only by default
      - "${MQTT_PUBLISH:-127.0.0.1:1883}:1883"
    healthcheck:
      test: ["CMD", "sh", "/mosquitto/config/healthcheck.sh"]
      interval: 30s
      timeout: 10s
      start_period: 10s
      retries: 3
    restart: unless-stopped
    mem_limit: 128m
    cpus: 0.5
    logging: *logging

  controller:
    <<: *icnn-mpc-image
    command: ["serve", "--config", "/etc/icnn-mpc/controller.toml"]
    environment:
      ICNN_MPC_MQTT__HOST: mosquitto
      ICNN_MPC_MQTT__PORT: "1883"
      ICNN_MPC_MQTT__USERNAME: controller
      ICNN_MPC_MQTT_PASSWORD_FILE: /run/secrets/mqtt_controller_password
      ICNN_MPC_API_TOKEN_FILE: /run/secrets/api_token
    secrets:
      - api_token
      - mqtt_controller_password
    volumes:
      - icnn-mpc-data:/var/lib/icnn-mpc
      # a file that must exist: a wrong CONTROLLER_CONFIG stops `up` with an error instead of
      # Docker creating an empty root-owned directory of that name; readable by uid 10001
      - type: bind
        source: ${CONTROLLER_CONFIG:-./deploy/controller.example.toml}
        target: /etc/icnn-mpc/controller.toml
        read_only: true
        bind:
          create_host_path: false
    ports:
      # every API request reaches the controller from this port's bridge address, so the audit
      # log names that address, not the client's (deploy/README.md)
      - "${API_PUBLISH:-127.0.0.1:8080}:8080"
    depends_on:
      mosquitto:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "/opt/icnn-mpc/.venv/bin/python", "-c", "import json, os, urllib.request; r = urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('ICNN_MPC_API__PORT', '8080') + '/health', timeout=4); raise SystemExit(0 if json.load(r).get('status') == 'ok' else 1)"]
      interval: 30s
      timeout: 5s
      start_period: 60s
      retries: 3
    restart: unless-stopped
    mem_limit: 1g
    cpus: 1.5
    logging: *logging

  # One-off commands that need torch (train, cv, experiment) on the controller's volume, in the
  # training variant of the image (icnn-mpc:train, built with PyTorch's CPU index):
  #   docker compose run --rm trainer train --data /var/lib/icnn-mpc/data.csv ...
  # Never started by `up`: the profile "train" is enabled only by naming the service.
  trainer:
    profiles: ["train"]
    build:
      context: .
      dockerfile: Dockerfile
      args:
        VARIANT: train
      secrets:
        - pipconf
    image: icnn-mpc:train
    command: ["--help"]
    volumes:
      - icnn-mpc-data:/var/lib/icnn-mpc
    healthcheck:
      disable: true  # a one-off command, no API
    restart: "no"
    mem_limit: 4g
    cpus: 2.0
    logging: *logging

volumes:
  mosquitto-data:
  icnn-mpc-data:

# Each secret is a file (deploy/make-secrets.sh makes them); a container sees it under
# /run/secrets/<name>. To take one from an environment variable of the host instead, replace its
# "file:" line by "environment: VARIABLE". pipconf is pip's configuration for building the
# training image (PyTorch's CPU index), in no image layer.
secrets:
  api_token:
    file: ${SECRETS_DIR:-./secrets}/api_token
  mqtt_controller_password:
    file: ${SECRETS_DIR:-./secrets}/mqtt_controller_password
  mqtt_gateway_password:
    file: ${SECRETS_DIR:-./secrets}/mqtt_gateway_password
  mqtt_weather_password:
    file: ${SECRETS_DIR:-./secrets}/mqtt_weather_password
  pipconf:
    file: ./deploy/pip-torch-cpu.conf
