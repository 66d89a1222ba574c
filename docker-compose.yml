# A whole icnn-mpc site: the broker and the controller; with `--profile sim` also the simulated
# room in place of the building's gateway. Usage, secrets, users: deploy/README.md.
#
#   deploy/make-secrets.sh                 # once: random secrets in ./secrets/
#   docker compose --profile sim up        # broker, controller and simulated room
#
# Variables (in .env or the shell; all listed in .env.example) choose the configuration file,
# where secrets are read from and on which host addresses the ports are published.
name: icnn-mpc

# One image for the controller and the simulated room, built from the Dockerfile.
x-icnn-mpc-image: &icnn-mpc-image
  build:
    context: .
    dockerfile: Dockerfile
  image: icnn-mpc:latest

services:
  mosquitto:
    image: eclipse-mosquitto:2
    # the password file from the secrets, then mosquitto (deploy/mosquitto/entrypoint.sh)
    command: ["sh", "/mosquitto/config/entrypoint.sh"]
    volumes:
      - ./deploy/mosquitto:/mosquitto/config:ro
      - mosquitto-data:/mosquitto/data
    secrets:
      - mqtt_controller_password
      - mqtt_gateway_password
      - mqtt_weather_password
      - mqtt_simroom_password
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
      - ${CONTROLLER_CONFIG:-./deploy/controller.example.toml}:/etc/icnn-mpc/controller.toml:ro
    ports:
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

  # The simulated room, in the place of the gateway and the weather source of a real site, on
  # the topic base of the example configuration's room. Both run in real time; for a faster
  # shared simulated clock add deploy/compose.fast.yml (see deploy/README.md).
  sim-room:
    profiles: ["sim"]
    <<: *icnn-mpc-image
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

volumes:
  mosquitto-data:
  icnn-mpc-data:

# Each secret is a file (deploy/make-secrets.sh makes them); a container sees it under
# /run/secrets/<name>. To take one from an environment variable of the host instead, replace its
# "file:" line by "environment: VARIABLE".
secrets:
  api_token:
    file: ${SECRETS_DIR:-./secrets}/api_token
  mqtt_controller_password:
    file: ${SECRETS_DIR:-./secrets}/mqtt_controller_password
  mqtt_gateway_password:
    file: ${SECRETS_DIR:-./secrets}/mqtt_gateway_password
  mqtt_weather_password:
    file: ${SECRETS_DIR:-./secrets}/mqtt_weather_password
  mqtt_simroom_password:
    file: ${SECRETS_DIR:-./secrets}/mqtt_simroom_password
