"""The best plan seen so far, judged on the true rollout: what makes a solver never worse.

Every plan an exact solver evaluates (no heat, full heat, box corners, each relaxation's plan)
is offered here; the answer is the cheapest of them. A solver therefore never returns a plan
whose true cost is above that of a plan it has already looked at, by construction rather than
by a comparison at the end.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import MPCProblem

Array = NDArray[np.float64]


class Incumbent:
    """Cheapest plan offered so far (``u_kwh``, ``cost``); starts with no heat and full heat."""

    def __init__(self, problem: MPCProblem) -> None:
        self.problem = problem
        n = problem.n_steps
        self.u_kwh = np.zeros(n)
        self.cost = np.inf
        self.offers = 0
        u_min, u_max = problem.settings.input_bounds_kwh
        for u in (np.zeros(n), np.full(n, u_min), np.full(n, u_max)):
            self.offer(np.clip(u, u_min, u_max))

    def offer(self, u_kwh: Array) -> bool:
        """Evaluate one plan (clipped to the input box, and snapped); True if it is the best."""
        u_min, u_max = self.problem.settings.input_bounds_kwh
        u = np.clip(np.asarray(u_kwh, dtype=np.float64), u_min, u_max)
        better = self._take(u, self.problem.evaluate(u)[2])
        snapped = snap_to_bounds(self.problem, u)
        if snapped is not None:
            better = self._take(snapped, self.problem.evaluate(snapped)[2]) or better
        return better

    def offer_batch(self, u_kwh: Array, temperature_c: Array) -> bool:
        """Plans (B, S) inside the input box with their true rollouts (B, S), already computed."""
        p = self.problem
        slack = np.maximum(temperature_c - p.upper_c, 0.0)
        if p.settings.enforce_lower_bound:
            slack = np.maximum(slack, p.lower_c - temperature_c)
        st = p.settings
        stage = (
            st.input_weight * u_kwh**2 + st.slack_weight * slack**2 + st.slack_linear_weight * slack
        )
        costs = stage @ p.step_periods
        best = int(np.argmin(costs))
        if not costs[best] < self.cost:
            return False
        # re-evaluated one by one so that the recorded cost is exactly problem.evaluate's
        return self._take(u_kwh[best].copy(), p.evaluate(u_kwh[best])[2])

    def _take(self, u: Array, cost: float) -> bool:
        self.offers += 1
        if cost < self.cost:
            self.u_kwh, self.cost = u, cost
            return True
        return False


def snap_to_bounds(problem: MPCProblem, u: Array, relative: float = 1e-6) -> Array | None:
    """``u`` with inputs within ``relative`` of the box's width moved onto the bound, or None.

    An interior-point solution never reaches a bound exactly: "no heat" comes back as -5e-9 kWh.
    """
    u_min, u_max = problem.settings.input_bounds_kwh
    tol = relative * (u_max - u_min)
    snapped = np.where(u - u_min < tol, u_min, np.where(u_max - u < tol, u_max, u))
    return None if np.array_equal(snapped, u) else snapped
