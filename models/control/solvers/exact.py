"""The exact solver: trivial optima first, then branch and bound on the epigraph relaxation.

No heat when ``trivial.no_heat_is_optimal`` proves it (no QP); otherwise ``branch_and_bound``,
whose root QP is exact when only upper bounds matter. The status comes from the certificate:
OPTIMAL when the proven gap is within ``branch_and_bound.gap_tolerance``, TIME_LIMIT when the
search was stopped (best plan and its gap), FEASIBLE when it ended without closing the gap (a
node no backend could certify). Every plan is the cheapest the solver evaluated (``incumbent``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from models.control.mpc import (
    Certificate,
    MPCProblem,
    MPCSolution,
    SolveStatus,
    no_plan,
    solution_from_plan,
)
from models.control.solvers.branch_and_bound import BranchAndBound, gap_tolerance
from models.control.solvers.incumbent import Incumbent
from models.control.solvers.qp import QPBackend
from models.control.solvers.relu_graph import ReluGraph
from models.control.solvers.trivial import no_heat_is_optimal


def solve_exact(problem: MPCProblem, backends: Sequence[QPBackend], name: str) -> MPCSolution:
    """Solve ``problem`` to a proven optimum (see the module docstring); never raises."""
    start = time.perf_counter()
    try:
        ReluGraph.check(problem)
    except ValueError as exc:
        return no_plan(problem, name, SolveStatus.ERROR, time.perf_counter() - start, str(exc))
    try:
        if no_heat_is_optimal(problem):
            u = np.zeros(problem.n_steps)
            cost = problem.evaluate(u)[2]
            certificate = Certificate(cost, 0.0, 0.0, 0.0, cost, 0.0, "no heat, monotone rollout")
            return solution_from_plan(
                problem, name, SolveStatus.OPTIMAL, u, time.perf_counter() - start,
                certificate=certificate,
                message="no heat: the free-floating rollout meets the bound heat would act on",
            )  # fmt: skip
        graph = ReluGraph(problem)
        incumbent = Incumbent(problem, graph)
        deadline = start + problem.settings.time_limit_s
        search = BranchAndBound(problem, graph, backends, incumbent, deadline).run()
        status = search.status(incumbent.cost)
        gap = incumbent.cost - search.lower_bound
        method = "epigraph QP" if search.nodes <= 1 else "branch and bound"
        certificate = Certificate(
            primal_objective=search.root_objective,
            duality_gap=search.root_duality_gap,
            primal_residual=search.root_primal_residual,
            dual_residual=search.root_dual_residual,
            lower_bound=search.lower_bound,
            gap=gap,
            method=method,
            nodes=search.nodes,
        )
        message = method if search.nodes <= 1 else f"{method}: {search.nodes} nodes"
        if status != SolveStatus.OPTIMAL:
            message += f"; gap {gap:.3g} (tolerance {gap_tolerance(incumbent.cost):.3g})"
            if search.timed_out:
                message += ", stopped at the time limit"
        return solution_from_plan(
            problem, name, status, incumbent.u_kwh, time.perf_counter() - start,
            iterations=search.qps, certificate=certificate, message=message,
        )  # fmt: skip
    except Exception as exc:  # a solver must never raise into the control loop
        return no_plan(problem, name, SolveStatus.ERROR, time.perf_counter() - start, repr(exc))
