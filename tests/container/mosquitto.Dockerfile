# The broker image of the container test (tests/test_container.py), in place of
# eclipse-mosquitto:2 where Docker Hub cannot be reached: the test's local Debian base image
# plus Debian's mosquitto and its clients (mosquitto_passwd, mosquitto_sub). The compose file
# runs it as it runs the eclipse image: deploy/mosquitto mounted at /mosquitto/config, its
# entrypoint.sh, its healthcheck.sh.
ARG BASE_IMAGE=icnn-mpc-base:bookworm
FROM ${BASE_IMAGE}
RUN apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
       mosquitto mosquitto-clients \
    && rm -rf /var/lib/apt/lists/*
# the VOLUME lines of eclipse-mosquitto:2, so that the test sees the anonymous volumes that
# image would leave where the compose file mounts nothing
VOLUME ["/mosquitto/data", "/mosquitto/log"]
