"""COBYLA, the paper's derivative-free local method (scipy), kept as the baseline.

Decision variables are (u, eps) as in paper eq. 8; all constraints go into one vector function
that evaluates the rollout once per point. The start is no heat, with the slack that makes it
feasible. COBYLA is local and tolerates small constraint violations; the returned plan is judged
like every other on the true rollout with its minimal slack.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from models.control.mpc import MPCProblem, MPCSolution, SolveStatus, no_plan, solution_from_plan

Array = NDArray[np.float64]


class _TimeUp(Exception):
    pass


def solve_cobyla(
    problem: MPCProblem, *, max_iterations: int = 4000, tol: float = 1e-7
) -> MPCSolution:
    start = time.perf_counter()
    deadline = start + problem.settings.time_limit_s
    n = problem.n_steps
    st = problem.settings
    u_min, u_max = st.input_bounds_kwh
    lower_on = st.enforce_lower_bound
    weights_u = problem.step_periods * st.input_weight
    weights_e = problem.step_periods * st.slack_weight
    linear_e = problem.step_periods * st.slack_linear_weight
    last: dict[str, Array | None] = {"x": None}

    def objective(x: Array) -> float:
        if time.perf_counter() > deadline:
            raise _TimeUp
        last["x"] = x
        u, eps = x[:n], x[n:]
        return float(weights_u @ u**2 + weights_e @ eps**2 + linear_e @ eps)

    def constraints(x: Array) -> Array:
        u, eps = x[:n], x[n:]
        temperature = problem.rollout(np.clip(u, u_min, u_max))
        parts = [problem.upper_c + eps - temperature, eps, u - u_min, u_max - u]
        if lower_on:
            parts.insert(1, temperature - problem.lower_c + eps)
        return np.concatenate(parts)

    try:
        u0 = np.clip(np.zeros(n), u_min, u_max)
        x0 = np.concatenate([u0, problem.minimal_slack(problem.rollout(u0))])
        try:
            res = minimize(
                objective,
                x0,
                method="COBYLA",
                constraints=[{"type": "ineq", "fun": constraints}],
                options={"maxiter": max_iterations, "rhobeg": 0.1, "tol": tol},
            )
            status = SolveStatus.FEASIBLE
            x, iterations, message = res.x, int(res.nfev), str(res.message)
        except _TimeUp:
            x = last["x"] if last["x"] is not None else x0
            status, iterations, message = SolveStatus.TIME_LIMIT, 0, "time limit"
        return solution_from_plan(
            problem,
            "cobyla",
            status,
            x[:n],
            time.perf_counter() - start,
            iterations=iterations,
            message=message,
            solver_slack_k=np.array(x[n:], dtype=np.float64),
        )
    except Exception as exc:  # never raise into the control loop
        return no_plan(problem, "cobyla", SolveStatus.ERROR, time.perf_counter() - start, repr(exc))
