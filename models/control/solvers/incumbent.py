"""The best plan seen so far, judged on the true rollout: what makes a solver never worse.

Every plan an exact solver evaluates (no heat, full heat, box corners, each relaxation's plan) is
offered here, in batches through the ReLU graph's rollout (the arithmetic of
``MPCProblem.rollout``); the answer is the cheapest, so a solver never returns a plan costlier
than one it has looked at. The solution's figures are recomputed by ``solution_from_plan``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import MPCProblem
from models.control.solvers.relu_graph import ReluGraph

Array = NDArray[np.float64]


class Incumbent:
    """Cheapest plan offered so far (``u_kwh``, ``cost``); starts with no heat and full heat."""

    def __init__(self, problem: MPCProblem, graph: ReluGraph) -> None:
        self.problem = problem
        self.graph = graph
        n = problem.n_steps
        self.u_kwh = np.zeros(n)
        self.cost = np.inf
        self.offers = 0
        u_min, u_max = problem.settings.input_bounds_kwh
        self.offer(np.clip(np.vstack([np.zeros(n), np.full(n, u_min), np.full(n, u_max)]),
                           u_min, u_max))  # fmt: skip

    def offer(self, u_kwh: Array) -> bool:
        """Plans (S,) or (B, S), clipped to the input box and also snapped; True if one is best."""
        u_min, u_max = self.problem.settings.input_bounds_kwh
        plans = np.clip(np.atleast_2d(np.asarray(u_kwh, dtype=np.float64)), u_min, u_max)
        snapped = snap_to_bounds(self.problem, plans)
        moved = np.any(snapped != plans, axis=1)
        if moved.any():
            plans = np.vstack([plans, snapped[moved]])
        return self.offer_batch(plans, self.graph.forward(plans)[0])

    def costs(self, u_kwh: Array) -> Array:
        """True costs of plans (B, S) inside the input box, by the graph's batched rollout."""
        plans = np.atleast_2d(u_kwh)
        return self._costs(plans, self.graph.forward(plans)[0])

    def _costs(self, u_kwh: Array, temperature_c: Array) -> Array:
        p = self.problem
        st = p.settings
        slack = np.maximum(temperature_c - p.upper_c, 0.0)
        if st.enforce_lower_bound:
            slack = np.maximum(slack, p.lower_c - temperature_c)
        stage = (
            st.input_weight * u_kwh**2 + st.slack_weight * slack**2 + st.slack_linear_weight * slack
        )
        costs: Array = stage @ p.step_periods
        return costs

    def offer_batch(self, u_kwh: Array, temperature_c: Array) -> bool:
        """Plans (B, S) inside the input box with their true rollouts (B, S), already computed."""
        costs = self._costs(u_kwh, temperature_c)
        self.offers += costs.size
        best = int(np.argmin(costs))
        if not costs[best] < self.cost:
            return False
        self.u_kwh, self.cost = u_kwh[best].copy(), float(costs[best])
        return True


def snap_to_bounds(problem: MPCProblem, u: Array, relative: float = 1e-6) -> Array:
    """``u`` (..., S) with inputs within ``relative`` of the box's width moved onto the bound.

    An interior-point solution never reaches a bound exactly: "no heat" comes back as -5e-9 kWh.
    """
    u_min, u_max = problem.settings.input_bounds_kwh
    tol = relative * (u_max - u_min)
    snapped: Array = np.where(u - u_min < tol, u_min, np.where(u_max - u < tol, u_max, u))
    return snapped
