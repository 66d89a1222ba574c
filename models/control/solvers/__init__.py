"""Solvers of the MPC problem behind one call, ``solve(problem, name) -> MPCSolution``.

=============  ==========================================================================
name           method
=============  ==========================================================================
``daqp``       the exact solver (``exact``): proven trivial optima, the epigraph QP, branch
               and bound for lower bounds; QPs by DAQP, refined by Clarabel where DAQP's
               answer does not certify. The default.
``clarabel``   the same, QPs by Clarabel, refined by DAQP
``osqp``       the same, QPs by OSQP, refined by Clarabel
``cobyla``     the paper's derivative-free local method, the baseline
=============  ==========================================================================

Every solver returns an immutable ``MPCSolution`` and never raises: a failure is a status. The
exact solvers differ only in which backend solves their QPs first: whether a QP's answer counts is
decided by the project's own certificate (``qp.dual_bound``), never by a backend's status.

Why Clarabel runs with its equilibration switched off. Clarabel rescales the rows and columns of
its KKT system (Ruiz equilibration, factors up to 1e4) and applies its stopping tolerances to the
rescaled problem. Where the rows are already scaled by the caller (the earlier epigraph QP scaled
rows by their largest coefficient and auxiliaries by their range), the two scalings compound, and
"Solved" at 1e-9 in Clarabel's norms meant primal residuals of 1e-6 and dual residuals of 1e-3 in
ours: a duality gap near zero at the wrong point, the false certificate that led to this design.
No tolerance or regularisation setting fixes that for every problem (each fixed one case and broke
another). The QPs here are left in their natural units, Clarabel's tolerances then refer to them
directly (measured on the branch-and-bound QPs: certified gaps of 1e-10 relative without
equilibration, 1e-7 with it), and every answer is checked by the dual bound whatever the settings.
DAQP (a dual active-set method) is fast on these small dense QPs but needs proximal iterations for
the auxiliaries' zero Hessian; where those stop early its bound does not certify and Clarabel
refines the node. HiGHS's QP solver was tried and dropped (bounds 1e-6 loose, solve errors).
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
