"""Good plans early: the convex-concave procedure on the epigraph QP, and a true-cost descent.

The convex-concave procedure imposes the lower comfort bound on the rollout's tangent (below the
convex rollout, so conservative) and the upper bound on the epigraph relaxation: every iterate is
feasible for the true model and the cost never increases. ``descend`` is a trust-region descent
on the true cost, which crosses the kinks where a tangent underestimates the rollout. Both are
local: they give the branch and bound good incumbents; it proves optimality.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from ctypes import c_int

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


def descend(
    problem: MPCProblem,
    u0: Array,
    iterations: int = 80,
    deadline: float = np.inf,
    cost: Callable[[Array], Array] | None = None,
) -> Array:
    """Trust-region descent on the true cost from u0; the best plan it reached.

    Each step solves paper eq. 8 on the rollout's linearisation at the current plan inside a box
    of radius r around it (DAQP), and is kept only if the *true* cost decreases; r doubles after
    a kept step and shrinks by 4 after a refused one. ``cost`` (plans (B, S) -> costs (B,))
    replaces ``MPCProblem.evaluate`` where the caller has a faster evaluation.
    """
    import daqp

    n = problem.n_steps
    st = problem.settings
    u_min, u_max = st.input_bounds_kwh
    width = u_max - u_min
    # a zero input weight would leave DAQP a singular Hessian: 1e-12 is far below any cost here
    h = np.diag(
        np.array([2 * st.input_weight + 1e-12, 2 * st.slack_weight]).repeat(n)
        * np.tile(problem.step_periods, 2)
    )
    f = np.concatenate([np.zeros(n), st.slack_linear_weight * problem.step_periods])
    def true_cost(plan: Array) -> float:
        if cost is not None:
            return float(cost(plan[None, :])[0])
        return problem.evaluate(plan)[2]

    u = np.clip(u0, u_min, u_max)
    value_u = true_cost(u)
    radius = 0.1 * width
    eye = np.eye(n)
    for _ in range(iterations):
        if radius < 1e-10 * width or time.perf_counter() > deadline:
            break
        t, jac = problem.rollout_jacobian(u)
        rows = [np.hstack([jac, -eye])]
        upper = [problem.upper_c - t + jac @ u]
        lower = [np.full(n, -1e30)]
        if st.enforce_lower_bound:
            rows.append(np.hstack([jac, eye]))
            upper.append(np.full(n, 1e30))
            lower.append(problem.lower_c - t + jac @ u)
        bu = np.concatenate([np.minimum(u + radius, u_max), np.full(n, 1e30), *upper])
        bl = np.concatenate([np.maximum(u - radius, u_min), np.zeros(n), *lower])
        x, _, flag, _ = daqp.solve(h, f, np.vstack(rows), bu, bl, np.zeros(bu.size, dtype=c_int))
        if flag < 1:
            radius /= 4.0
            continue
        step = np.clip(x[:n], u_min, u_max)
        value = true_cost(step)
        if value < value_u:
            u, value_u = step, value
            radius = min(2.0 * radius, width)
        else:
            radius /= 4.0
    return u


def starts(problem: MPCProblem, u_first: Array) -> list[Array]:
    """Linearisation points of the convex-concave procedure: ``u_first``, the root's plan."""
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
