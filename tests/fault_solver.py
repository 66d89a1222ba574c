"""A test-only MPC solver that misbehaves on cue: registered into ``SOLVERS`` by the test
process or by ``serve_with_fault_solver.py``; production code knows nothing of it.

The behaviour of each solve is the next line of the file named by ``ICNN_MPC_TEST_FAULTS``
(``hang``, ``raise`` or ``ok``; a missing file or an empty list means ``ok``). ``hang`` sleeps
for ``ICNN_MPC_TEST_HANG_S`` seconds (default 60), as a solver stuck in a loop would; ``ok``
solves with Clarabel.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from models.control.mpc import MPCProblem, MPCSolution
from models.control.solvers import SOLVERS

NAME = "fault"
_lock = threading.Lock()


class InjectedFault(RuntimeError):
    """The failure the test asked for."""


def next_behaviour() -> str:
    path = os.environ.get("ICNN_MPC_TEST_FAULTS")
    if not path:
        return "ok"
    with _lock:
        file = Path(path)
        lines = file.read_text().split() if file.exists() else []
        if not lines:
            return "ok"
        file.write_text("\n".join(lines[1:]))
        return lines[0]


def solve_with_faults(problem: MPCProblem) -> MPCSolution:
    behaviour = next_behaviour()
    if behaviour == "hang":
        time.sleep(float(os.environ.get("ICNN_MPC_TEST_HANG_S", "60")))
    elif behaviour == "raise":
        raise InjectedFault("injected solver failure")
    return SOLVERS["clarabel"](problem)


def register() -> None:
    SOLVERS[NAME] = solve_with_faults
