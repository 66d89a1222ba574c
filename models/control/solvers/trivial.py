"""Trivial optima, proven before any QP: no heat when the free-floating room needs none.

The rollout is non-decreasing in every input ("mpc" networks, see ``relu_graph``). In cooling
mode ``u <= 0``, so every plan's temperatures lie at or below those of no heat, ``T(u) <= T(0)``
step by step. If ``T(0)`` meets the upper bounds, no plan has an upper violation, and each
plan's lower violation ``T_min - T(u)`` is at least that of no heat: its slack, hence its slack
cost, is at least no heat's, and its input cost ``R u^2`` is at least 0. No heat is then the
global optimum, whatever the lower bound does (a cold room stays cold: cooling cannot help).
Heating mirrors this: ``T(u) >= T(0)``, and no heat is optimal when ``T(0)`` meets the lower
bounds, whatever the upper bound does. This is the common case at night and between seasons.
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
