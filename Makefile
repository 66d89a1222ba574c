# The two commands of the README. Each installs what it needs first (deploy/setup.sh).
.PHONY: quickstart test lint setup

setup:
	deploy/setup.sh

# Main job (until the live demo exists): simulate a year of the UMAR room, train the 20-minute
# and 180-minute PICNNs, and benchmark the MPC solvers on them. Results land in out/quickstart/.
quickstart: setup
	.venv/bin/python -m service.cli.quickstart --out out/quickstart

lint:
	.venv/bin/ruff check .
	.venv/bin/mypy

# Tests: install (with test tools), lint and type-check, then the whole suite. pytest starts its
# own mosquitto on a free port.
test:
	deploy/setup.sh --dev
	.venv/bin/ruff check .
	.venv/bin/mypy
	.venv/bin/python -m pytest -q
