# The commands of the README. Each installs what it needs first (deploy/setup.sh).
.PHONY: demo quickstart test check lint setup

setup:
	deploy/setup.sh

# The main command: a simulated site on this machine (broker, simulated room at 60x, controller
# with models trained on simulated data, dashboard); Ctrl-C stops it. Options go in DEMO_ARGS,
# e.g. `make demo DEMO_ARGS="--speed 600"`; see `icnn-mpc demo --help`.
DEMO_ARGS ?=
demo: setup
	.venv/bin/icnn-mpc demo $(DEMO_ARGS)

# The offline study of the core: simulate a year of the UMAR room, train the 20-minute and
# 180-minute PICNNs, and benchmark the MPC solvers on them. Results land in out/quickstart/.
quickstart: setup
	.venv/bin/python -m service.cli.quickstart --out out/quickstart

lint:
	.venv/bin/ruff check .
	.venv/bin/mypy

# Tests: install (with test tools), lint and type-check, then the whole suite on two workers
# (pytest-xdist). pytest starts its own mosquitto on a free port. The live tests (real processes
# on an accelerated clock) are one xdist group, run one at a time on one worker (tests/conftest.py).
test:
	deploy/setup.sh --dev
	.venv/bin/ruff check .
	.venv/bin/mypy
	.venv/bin/python -m pytest -q -n 2 --dist loadgroup

# The edit loop, once `make test` (or `deploy/setup.sh --dev`) has installed the tools: ruff,
# then the fast tier, every test not marked slow (none starts a process or trains a model; see
# tests/conftest.py), on two workers (pytest-xdist: none shares a port or a file), in under 90 s
# on two cores. mypy is left out: it checks the whole tree,
# which from a cold cache (a fresh clone) takes about as long as the fast tests themselves and
# would break that bound. Run `make lint` before a commit; `make test` and CI run mypy too.
check:
	.venv/bin/ruff check .
	.venv/bin/python -m pytest -q -m "not slow" -n 2
