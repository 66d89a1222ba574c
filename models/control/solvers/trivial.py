"""Trivial optima, proven before any QP: no heat when the free-floating room needs none.

The rollout is non-decreasing in every input (``relu_graph``). In cooling (``u <= 0``) every
plan is at or below no heat, ``T(u) <= T(0)``; if ``T(0)`` meets the upper bounds, no plan has
less slack or a lower input cost, so no heat is the global optimum whatever the lower bound
does. Heating mirrors this at the lower bounds.
"""

from __future__ import annotations

import numpy as np

from models.control.mpc import MPCProblem


def no_heat_is_optimal(problem: MPCProblem) -> bool:
    """True when the monotonicity argument above proves u = 0 globally optimal."""
    temperature = problem.rollout(np.zeros(problem.n_steps))
    if problem.settings.mode == "cooling":
        return bool(np.all(temperature <= problem.upper_c))
    if not problem.settings.enforce_lower_bound:
        return True
    return bool(np.all(temperature >= problem.lower_c))
