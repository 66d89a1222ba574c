# The simulated site faster than real time: controller and simulated room on one simulated
# clock (the --clock-start/--speed/--clock-anchor options of both commands, the same values).
#
#   SIM_CLOCK_ANCHOR=$(date -u +%Y-%m-%dT%H:%M:00Z) \
#     docker compose -f docker-compose.yml -f deploy/compose.fast.yml --profile sim up
#
# The anchor is required and fixed for the run, so that a restarted container rejoins the same
# time base; SIM_SPEED (default 60: a control cycle every 20 s) and SIM_CLOCK_START (the
# simulated time at the anchor) are optional. These commands replace those of
# docker-compose.yml.
services:
  controller:
    command: ["serve", "--config", "/etc/icnn-mpc/controller.toml",
              "--clock-start", "${SIM_CLOCK_START:-2026-07-01T06:00:00Z}",
              "--speed", "${SIM_SPEED:-60}",
              "--clock-anchor", "${SIM_CLOCK_ANCHOR:?set SIM_CLOCK_ANCHOR to the UTC time now}"]
  sim-room:
    command: ["sim-room", "--host", "mosquitto", "--port", "1883",
              "--base", "icnn-mpc/nest/bedroom-1", "--username", "simroom",
              "--clock-start", "${SIM_CLOCK_START:-2026-07-01T06:00:00Z}",
              "--speed", "${SIM_SPEED:-60}",
              "--clock-anchor", "${SIM_CLOCK_ANCHOR:?set SIM_CLOCK_ANCHOR to the UTC time now}"]
