"""A brute-force check of the exact solver: dense random search and local refinement.

It shares nothing with the exact solver but the problem's true rollout: candidates are judged
with the batched numeric ``models.icnn.rollout.rollout`` and ``MPCProblem.evaluate``; the best
few are refined by ``local_search.descend``, a trust-region descent on the true cost that uses
the rollout's own (sub)gradient. (Powell's method on the penalised cost and SLSQP on paper eq. 8
were tried: both stop at the kinks of the rollout, 1 % to 10 % above the optimum.) The exact
solver uses the same descent to improve its plans; the check stays independent of what proves
optimality there, the bounds. It proves nothing; it finds very good plans, so
an exact solver's "optimal" must never be beaten by it, and its plans must never beat the
exact solver's by more than the stated tolerance.

Candidates: the corners of the input box, random points (a share of their coordinates put on a
bound, where optima often sit: no heat in some steps), and a grid along the box's diagonal.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import MPCProblem, MPCSolution, SolveStatus, solution_from_plan
from models.control.solvers.local_search import descend
from models.icnn.rollout import RolloutWindow, rollout

Array = NDArray[np.float64]


def batch_costs(problem: MPCProblem, u_kwh: Array) -> Array:
    """True costs of plans (B, S) inside the input box, with the batched numeric rollout."""
    b = u_kwh.shape[0]
    w = problem.window
    window = RolloutWindow(
        start_s=np.repeat(w.start_s, b),
        room_history_c=np.repeat(w.room_history_c, b, axis=0),
        neighbor_c=np.repeat(w.neighbor_c, b),
        ambient_c=np.repeat(w.ambient_c, b, axis=0),
        solar_w_m2=np.repeat(w.solar_w_m2, b, axis=0),
    )
    t = rollout(problem.horizon, window, u_kwh * problem.step_periods[None, :]).room_temperature_c
    st = problem.settings
    slack = np.maximum(t - problem.upper_c, 0.0)
    if st.enforce_lower_bound:
        slack = np.maximum(slack, problem.lower_c - t)
    stage = st.input_weight * u_kwh**2 + st.slack_weight * slack**2 + st.slack_linear_weight * slack
    costs: Array = stage @ problem.step_periods
    return costs


def candidates(problem: MPCProblem, samples: int, rng: np.random.Generator) -> Array:
    """Corners, random points (30 % of coordinates on a bound) and the box's diagonal."""
    n = problem.n_steps
    u_min, u_max = problem.settings.input_bounds_kwh
    corners = np.array(np.meshgrid(*([[u_min, u_max]] * n), indexing="ij")).reshape(n, -1).T
    points = rng.uniform(u_min, u_max, size=(samples, n))
    on_bound = rng.random((samples, n)) < 0.3
    points[on_bound] = np.where(rng.random(int(on_bound.sum())) < 0.5, u_min, u_max)
    diagonal = np.linspace(u_min, u_max, 201)[:, None].repeat(n, axis=1)
    return np.concatenate([corners, points, diagonal])


def brute_force(
    problem: MPCProblem, samples: int = 20000, refine: int = 24, hops: int = 12, seed: int = 0
) -> MPCSolution:
    """The best plan of ``samples`` random candidates, ``refine`` refinements from the
    best distinct ones, then ``hops`` refinements from random perturbations of the best plan
    (basin hopping: the piecewise-affine rollout has many local optima)."""
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    u_min, u_max = problem.settings.input_bounds_kwh
    points = candidates(problem, samples, rng)
    costs = batch_costs(problem, points)
    order = np.argsort(costs)
    best_u, best = points[order[0]].copy(), float(costs[order[0]])
    starts: list[Array] = []
    for i in order:
        if len(starts) == refine:
            break
        # distinct basins: skip candidates close to a start already taken
        if all(np.max(np.abs(points[i] - s)) > 0.05 * (u_max - u_min) for s in starts):
            starts.append(points[i])
    for x0 in starts:
        u = descend(problem, x0)
        value = problem.evaluate(u)[2]
        if value < best:
            best, best_u = value, u
    for k in range(hops):
        radius = 0.1 * (u_max - u_min) * 0.7**k
        x0 = np.clip(best_u + rng.uniform(-radius, radius, problem.n_steps), u_min, u_max)
        u = descend(problem, x0)
        value = problem.evaluate(u)[2]
        if value < best:
            best, best_u = value, u
    return solution_from_plan(
        problem,
        "brute-force",
        SolveStatus.FEASIBLE,
        best_u,
        time.perf_counter() - start,
        message=f"{points.shape[0]} candidates, {len(starts) + hops} refinements",
    )
