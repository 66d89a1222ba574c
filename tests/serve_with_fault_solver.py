"""``icnn-mpc`` with the test-only ``fault`` solver registered (see fault_solver.py)."""

from __future__ import annotations

import sys

import fault_solver
from service.cli import main

if __name__ == "__main__":
    fault_solver.register()
    sys.exit(main())
