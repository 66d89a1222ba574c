"""Solvers of the MPC problem behind one call, ``solve(problem, name) -> MPCSolution``.

=============  ==========================================================================
name           method
=============  ==========================================================================
``clarabel``   epigraph QP (exact for upper bounds, with a duality-gap certificate) solved by
               Clarabel; lower bounds by the convex-concave procedure. The default.
``osqp``       the same, solved by OSQP (first order, polished)
``cobyla``     the paper's derivative-free local method, the baseline
=============  ==========================================================================

Every solver returns an immutable ``MPCSolution`` and never raises: a failure is a status.

Backends were chosen by measurement (``icnn-mpc bench-solver``). Clarabel solves the scaled
epigraph QP to a duality gap near 1e-10 in a few milliseconds. OSQP reaches the same optima
after polishing but needs thousands of iterations on some instances. HiGHS's QP solver was tried
and dropped: on these problems it stopped at objectives up to 10 % above the optimum and failed
on some of the subproblems of the lower-bound iterations.
"""

from __future__ import annotations

from collections.abc import Callable

from models.control.mpc import MPCProblem, MPCSolution, SolveStatus, no_plan
from models.control.solvers.cobyla import solve_cobyla
from models.control.solvers.epigraph import solve_exact
from models.control.solvers.qp_clarabel import ClarabelBackend
from models.control.solvers.qp_osqp import OsqpBackend

DEFAULT_SOLVER = "clarabel"

SOLVERS: dict[str, Callable[[MPCProblem], MPCSolution]] = {
    "clarabel": lambda p: solve_exact(p, ClarabelBackend(), "clarabel"),
    "osqp": lambda p: solve_exact(p, OsqpBackend(), "osqp"),
    "cobyla": solve_cobyla,
}


def solve(problem: MPCProblem, solver: str = DEFAULT_SOLVER) -> MPCSolution:
    """Solve ``problem`` with the named solver; an unknown name is an ERROR status, not raised."""
    fn = SOLVERS.get(solver)
    if fn is None:
        return no_plan(problem, solver, SolveStatus.ERROR, 0.0, f"unknown solver {solver!r}")
    return fn(problem)
