# The container test's simulated room (tests/test_container.py), with deploy/compose.sim.yml:
# the image of compose.test.yml.
services:
  sim-room:
    build:
      args:
        BASE_IMAGE: ${TEST_BASE_IMAGE:?}
      secrets:
        - pipconf
        - pipcert
    image: ${TEST_IMAGE:?}
