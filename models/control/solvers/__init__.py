"""Solvers of the MPC problem behind one call, ``solve(problem, name) -> MPCSolution``.

``daqp`` (the default), ``clarabel`` and ``osqp`` are the exact solver (``exact``) with that QP
backend first and another refining the QPs it does not certify (``_chain``); ``cobyla`` is the
paper's derivative-free local method, the baseline. Every solver returns an immutable
``MPCSolution`` and never raises: a failure is a status. Whether a QP's answer counts is decided
by ``qp.dual_bound``, never by a backend's status. The backend choices: docs/decisions.md.
"""

from __future__ import annotations

from collections.abc import Callable

from models.control.mpc import MPCProblem, MPCSolution, SolveStatus, no_plan
from models.control.solvers.cobyla import solve_cobyla
from models.control.solvers.exact import solve_exact
from models.control.solvers.qp import QPBackend
from models.control.solvers.qp_clarabel import ClarabelBackend
from models.control.solvers.qp_daqp import DaqpBackend
from models.control.solvers.qp_osqp import OsqpBackend

DEFAULT_SOLVER = "daqp"


def _chain(name: str) -> tuple[QPBackend, ...]:
    """The backends of an exact solver: its own first, then the one that refines it."""
    clarabel = ClarabelBackend(equilibrate=False)
    chains: dict[str, tuple[QPBackend, ...]] = {
        "daqp": (DaqpBackend(), clarabel),
        "clarabel": (clarabel, DaqpBackend()),
        "osqp": (OsqpBackend(), clarabel),
    }
    return chains[name]


def _exact(name: str) -> Callable[[MPCProblem], MPCSolution]:
    return lambda problem: solve_exact(problem, _chain(name), name)


#: Solvers that need "mpc" networks (convex and monotone along rollouts).
EXACT_SOLVERS = frozenset({"daqp", "clarabel", "osqp"})

SOLVERS: dict[str, Callable[[MPCProblem], MPCSolution]] = {
    **{name: _exact(name) for name in sorted(EXACT_SOLVERS)},
    "cobyla": solve_cobyla,
}


def solve(problem: MPCProblem, solver: str = DEFAULT_SOLVER) -> MPCSolution:
    """Solve ``problem`` with the named solver; an unknown name is an ERROR status, not raised."""
    fn = SOLVERS.get(solver)
    if fn is None:
        return no_plan(problem, solver, SolveStatus.ERROR, 0.0, f"unknown solver {solver!r}")
    return fn(problem)
