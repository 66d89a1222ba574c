# The container test's additions to the site's compose files (tests/test_container.py): images
# built from the test's local Debian base (no registry needed), the broker from Debian's
# mosquitto package, pip's configuration and CA bundle for the build as secrets, and health
# checks every 2 s so that `up --wait` returns in seconds. Variables: set by the test. The
# simulated room's part is compose.test-sim.yml, given with deploy/compose.sim.yml only.
services:
  mosquitto:
    build:
      context: tests/container
      dockerfile: mosquitto.Dockerfile
      args:
        BASE_IMAGE: ${TEST_BASE_IMAGE:?}
    healthcheck:
      interval: 2s
  controller:
    build:
      args:
        BASE_IMAGE: ${TEST_BASE_IMAGE:?}
      secrets:
        - pipconf
        - pipcert
    image: ${TEST_IMAGE:?}
    healthcheck:
      interval: 2s
secrets:
  pipconf:
    file: ${TEST_PIP_CONF:?}
  pipcert:
    file: ${TEST_PIP_CERT:?}
