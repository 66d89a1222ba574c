"""A brute-force check of the exact solver: dense random search and local refinement.

Candidates (the corners of the input box, random points with a share of their coordinates on a
bound, a grid along the box's diagonal) are judged by the true rollout
(``models.icnn.rollout.rollout``, ``MPCProblem.evaluate``), and the best few refined by
``local_search.descend``; nothing of the exact solver's bounds is used. It proves nothing: an
exact solver's "optimal" must never be beaten by it, and its plans must never beat the exact
solver's by more than the stated tolerance. ``docs/decisions.md`` says why it is built so.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import (
    MPCProblem,
    MPCSolution,
    SolveStatus,
    minimal_slack_k,
    solution_from_plan,
    stage_costs,
)
from models.control.solvers.local_search import descend
from models.icnn.rollout import RolloutWindow, rollout

Array = NDArray[np.float64]


def repeated_window(window: RolloutWindow, copies: int) -> RolloutWindow:
    """A batch of ``copies`` of a one-state rollout window, to judge that many plans at once."""
    return RolloutWindow(
        start_s=np.repeat(window.start_s, copies),
        room_history_c=np.repeat(window.room_history_c, copies, axis=0),
        neighbor_c=np.repeat(window.neighbor_c, copies),
        ambient_c=np.repeat(window.ambient_c, copies, axis=0),
        solar_w_m2=np.repeat(window.solar_w_m2, copies, axis=0),
    )


def batch_plan_costs(problem: MPCProblem, temperature_c: Array, u_kwh: Array) -> Array:
    """Costs (B,) of plans ``u_kwh`` (B, S) whose true end-of-step temperatures are
    ``temperature_c`` (B, S): the problem's minimal slack and cost, a batch at a time."""
    slack = minimal_slack_k(temperature_c, problem.lower_c, problem.upper_c,
                            problem.settings.enforce_lower_bound)
    costs: Array = stage_costs(problem.settings, u_kwh, slack) @ problem.step_periods
    return costs


def batch_costs(problem: MPCProblem, u_kwh: Array) -> Array:
    """True costs of plans (B, S) inside the input box, with the batched numeric rollout."""
    window = repeated_window(problem.window, u_kwh.shape[0])
    t = rollout(problem.horizon, window, u_kwh * problem.step_periods[None, :]).room_temperature_c
    return batch_plan_costs(problem, t, u_kwh)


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
