"""Good plans early: the convex-concave procedure on the epigraph QP, from a few starts.

A branch and bound prunes by comparing bounds with the best plan known, so it is only as fast as
that plan is good. The convex-concave procedure finds good plans in a few QPs: at the point u_j
the convex rollout lies above its tangent, ``T(u) >= T(u_j) + G_j (u - u_j)``, so imposing the
lower comfort bound on the tangent is conservative; the upper bound stays on the epigraph
relaxation (exact and conservative, see ``epigraph``). Every iterate is then feasible for the
true model and the cost never increases (u_j is feasible for the next QP). It is local: the
branch and bound, not this, proves optimality.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import MPCProblem, SolveStatus
from models.control.solvers.epigraph import relax
from models.control.solvers.incumbent import Incumbent
from models.control.solvers.qp import QPBackend, QPResult
from models.control.solvers.relu_graph import ReluGraph

Array = NDArray[np.float64]

MAX_ITERATIONS = 10
RELATIVE_DECREASE = 1e-9
#: The tangent is imposed this far inside the band, K (see ``branch_and_bound.BAND_MARGIN_K``).
TANGENT_MARGIN_K = 1e-9


def starts(problem: MPCProblem, u_first: Array) -> list[Array]:
    """Linearisation points: ``u_first``, the root relaxation's plan.

    A second start at full heat (the side of the box where the lower bound is met) was measured
    on the lower-bound problems of the tests and the population: it rarely found a better plan,
    and the search finds the rest at less cost.
    """
    return [u_first]


def convex_concave(
    problem: MPCProblem,
    graph: ReluGraph,
    backends: Sequence[QPBackend],
    incumbent: Incumbent,
    u0: Array,
    deadline: float,
) -> int:
    """One run from ``u0``; every iterate is offered to ``incumbent``. Returns the QPs solved."""
    u_min, u_max = problem.settings.input_bounds_kwh
    n = problem.n_steps
    lo, hi = np.full(n, u_min), np.full(n, u_max)
    pre = graph.forward(np.vstack([lo, hi]))[1]
    point = np.clip(u0, u_min, u_max)
    best = problem.evaluate(point)[2]
    solved = 0
    for _ in range(MAX_ITERATIONS):
        if time.perf_counter() > deadline:
            break
        temperature, jac = problem.rollout_jacobian(point)
        rhs = problem.lower_c + TANGENT_MARGIN_K - temperature + jac @ point
        relaxation = relax(graph, lo, hi, pre[0], pre[1], lower_tangent=(jac, rhs))
        qp = relaxation.primal_qp(TANGENT_MARGIN_K)
        result: QPResult | None = None
        for backend in backends:
            result = backend.solve(qp, max(deadline - time.perf_counter(), 1e-3))
            solved += 1
            if result.status in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE) and np.all(
                np.isfinite(result.x)
            ):
                break
            result = None
        if result is None:
            break
        candidate = np.clip(relaxation.inputs(result.x), u_min, u_max)
        incumbent.offer(candidate)
        cost = problem.evaluate(candidate)[2]
        if not cost < best - RELATIVE_DECREASE * abs(best):
            break
        best, point = cost, candidate
    return solved
