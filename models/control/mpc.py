"""The MPC problem of the paper (eq. 8) as data, and the immutable result every solver returns.

    minimise    sum_k p_k (R u_k^2 + lambda eps_k^2 + mu eps_k)
    subject to  T_min,k - eps_k <= T_{k+1}(u) <= T_max,k + eps_k,   eps_k >= 0,
                u_min <= u_k <= u_max,                              k = 0 .. S-1

``T_{k+1}(u)`` is the ICNN rollout over the horizon (``models.icnn.rollout``), the comfort bounds
hold at the end of each step. Decisions are move blocked: ``u_k`` is the heat per 20-minute base
period in kWh (the paper's -0.6 kWh .. 0 for cooling), held over step k of ``p_k`` base periods
(1 for a 20-minute step, 9 for a 180-minute one), and the stage cost is weighted by ``p_k``. The
linear slack term ``mu eps_k`` is ours (``slack_linear_weight``; 0 gives the paper's cost, and
``docs/decisions.md`` says why). The problem is built once per cycle; solvers
(``models.control.solvers``) read it and never write to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from models.control.comfort import ComfortBand
from models.icnn.network import AffineStack
from models.icnn.rollout import Horizon, RolloutWindow, feature_expressions
from models.room.valve import duty_from_heat

Array = NDArray[np.float64]
Mode = Literal["cooling", "heating"]


@dataclass(frozen=True)
class MPCSettings:
    """Weights and limits of the MPC problem; defaults are the paper's experiment.

    input_weight : R, per kWh^2 of heat per base period
    slack_weight : lambda, per K^2 of comfort violation
    slack_linear_weight : mu, per K of comfort violation (exact penalty; 0 for the paper's cost)
    max_heat_kwh : the panels' capacity, heat per 20-minute base period, kWh (> 0); cooling
        allows u in [-max_heat_kwh, 0], heating u in [0, max_heat_kwh]
    mode : "cooling" or "heating"
    enforce_lower_bound : impose the lower comfort bound (the non-convex part, see solvers)
    time_limit_s : hard limit on one solve, wall-clock seconds
    """

    input_weight: float = 1.0
    slack_weight: float = 100.0
    slack_linear_weight: float = 1000.0
    max_heat_kwh: float = 0.6
    mode: Mode = "cooling"
    enforce_lower_bound: bool = True
    time_limit_s: float = 5.0

    def __post_init__(self) -> None:
        weights = (self.input_weight, self.slack_weight, self.slack_linear_weight)
        if not (min(weights) >= 0 and self.slack_weight > 0 and self.max_heat_kwh > 0):
            raise ValueError(
                "MPC settings: need input_weight >= 0, slack_weight > 0, slack_linear_weight >= 0,"
                f" max_heat_kwh > 0; got {weights}, {self.max_heat_kwh}"
            )
        if self.mode not in ("cooling", "heating"):
            raise ValueError(
                f"MPC settings: mode must be 'cooling' or 'heating', got {self.mode!r}"
            )
        if not (self.time_limit_s > 0):
            raise ValueError(
                f"MPC settings: time_limit_s must be positive, got {self.time_limit_s}"
            )

    @property
    def input_bounds_kwh(self) -> tuple[float, float]:
        """(u_min, u_max) per base period in kWh."""
        if self.mode == "cooling":
            return -self.max_heat_kwh, 0.0
        return 0.0, self.max_heat_kwh


def minimal_slack_k(temperature_c: Array, lower_c: Array, upper_c: Array,
                    enforce_lower_bound: bool) -> Array:
    """Smallest eps_k >= 0 that makes ``temperature_c`` feasible for the band, K.

    temperature_c, lower_c, upper_c : shape (S,), C, at the end of every step
    """
    upper = np.maximum(temperature_c - upper_c, 0.0)
    if not enforce_lower_bound:
        return upper
    return np.maximum(upper, np.maximum(lower_c - temperature_c, 0.0))


def stage_costs(settings: MPCSettings, u_kwh: Array, slack_k: Array) -> Array:
    """The stage cost R u^2 + lambda eps^2 + mu eps of every step, element by element; u_kwh
    (kWh per base period) and slack_k (K) of the same shape, (S,) or a batch (B, S)."""
    st = settings
    stage: Array = (st.input_weight * u_kwh**2 + st.slack_weight * slack_k**2
                    + st.slack_linear_weight * slack_k)
    return stage


def plan_cost(settings: MPCSettings, step_periods: Array | NDArray[np.int64], u_kwh: Array,
              slack_k: Array) -> float:
    """The MPC's objective sum_k p_k (R u_k^2 + lambda eps_k^2 + mu eps_k), where p_k is the
    number of base periods of step k; u_kwh (kWh per base period) and slack_k (K) shape (S,)."""
    u = np.asarray(u_kwh, dtype=np.float64)
    eps = np.asarray(slack_k, dtype=np.float64)
    return float(np.sum(step_periods * stage_costs(settings, u, eps)))


class PlanCost:
    """How every problem with the MPC's cost judges a plan: the minimal slack on its band
    ``lower_c``..``upper_c`` (S,), C, and the cost under its ``settings`` with steps of
    ``step_periods`` (S,) base periods, both for the true temperatures at the end of every step
    that the problem computes (:meth:`end_temperature_c`)."""

    if TYPE_CHECKING:
        lower_c: Array
        upper_c: Array
        settings: MPCSettings

        @property
        def step_periods(self) -> Array | NDArray[np.int64]: ...

    def end_temperature_c(self, u_kwh: Array) -> Array:
        """The true room temperature at the end of every step under ``u_kwh`` (S,), C."""
        raise NotImplementedError

    def minimal_slack(self, temperature_c: Array) -> Array:
        """Smallest eps_k >= 0 that makes ``temperature_c`` (S,) feasible, K."""
        return minimal_slack_k(temperature_c, self.lower_c, self.upper_c,
                               self.settings.enforce_lower_bound)

    def cost(self, u_kwh: Array, slack_k: Array) -> float:
        """The objective sum_k p_k (R u_k^2 + lambda eps_k^2 + mu eps_k) (:func:`plan_cost`)."""
        return plan_cost(self.settings, self.step_periods, u_kwh, slack_k)

    def evaluate(self, u_kwh: Array) -> tuple[Array, Array, float]:
        """(true temperatures, minimal slack, cost) of an input sequence: how plans are judged."""
        temperature = self.end_temperature_c(u_kwh)
        slack = self.minimal_slack(temperature)
        return temperature, slack, self.cost(u_kwh, slack)


@dataclass(frozen=True)
class MPCProblem(PlanCost):
    """One instance of paper eq. 8: horizon, state and forecast, comfort band, weights.

    Attributes
    ----------
    horizon : the prediction steps and their networks
    window : initial state and forecast, batch of exactly one
    lower_c, upper_c : shape (S,), comfort bounds at the end of each step, C
    settings : weights, input bounds, mode
    """

    horizon: Horizon
    window: RolloutWindow
    lower_c: Array
    upper_c: Array
    settings: MPCSettings = field(default_factory=MPCSettings)

    def __post_init__(self) -> None:
        if self.window.batch != 1:
            raise ValueError(f"an MPC problem holds one state, got a batch of {self.window.batch}")
        self.window.check(self.horizon)
        s = self.horizon.n_steps
        for name in ("lower_c", "upper_c"):
            arr = getattr(self, name)
            if arr.shape != (s,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: expected {s} finite values, got {arr!r}")
        if np.any(self.lower_c >= self.upper_c):
            raise ValueError("comfort band: lower_c must be below upper_c at every step")
        for name in ("room_history_c", "neighbor_c", "ambient_c", "solar_w_m2"):
            if not np.all(np.isfinite(getattr(self.window, name))):
                raise ValueError(f"rollout window {name} holds a missing or non-finite value")

    @classmethod
    def build(
        cls,
        horizon: Horizon,
        window: RolloutWindow,
        comfort: ComfortBand,
        settings: MPCSettings | None = None,
    ) -> MPCProblem:
        """The problem with comfort bounds taken from ``comfort`` at the end of every step."""
        ends = window.start_s[0] + horizon.end_offsets_s
        lower, upper = comfort.bounds(ends)
        return cls(horizon, window, lower, upper, settings or MPCSettings())

    # -- derived data, computed once -------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return self.horizon.n_steps

    @cached_property
    def step_periods(self) -> Array:
        """p_k, base periods per step, shape (S,)."""
        return self.horizon.step_periods.astype(np.float64)

    @property
    def initial_temperature_c(self) -> float:
        return float(self.window.room_history_c[0, -1])

    @cached_property
    def expressions(self) -> Array:
        """Feature expressions of every step, shape (S, 11, 1 + 2 S); see rollout."""
        expressions: Array = feature_expressions(self.horizon, self.window)[0]
        return expressions

    @cached_property
    def stacks(self) -> tuple[AffineStack, ...]:
        """Each step's network with its context fixed (context features are constant)."""
        return tuple(
            step.model.affine_stack(self.expressions[s, :, 0])
            for s, step in enumerate(self.horizon.steps)
        )

    # -- the true model ----------------------------------------------------------------------
    def step_features(self, s: int, delta: Array, u: Array) -> Array:
        """Features (11,) of step s given earlier changes ``delta`` (S,) and inputs ``u`` (S,)."""
        e = self.expressions[s]
        n = self.n_steps
        features: Array = (
            e[:, 0] + e[:, 1 : 1 + n] @ delta + e[:, 1 + n :] @ (self.step_periods * u)
        )
        return features

    def rollout(self, u_kwh: Array) -> Array:
        """True predicted room temperature at the end of each step, shape (S,), C."""
        u = np.asarray(u_kwh, dtype=np.float64)
        delta = np.zeros(self.n_steps)
        for s, stack in enumerate(self.stacks):
            delta[s] = stack.predict(self.step_features(s, delta, u))
        return self.initial_temperature_c + np.cumsum(delta)

    def rollout_jacobian(self, u_kwh: Array) -> tuple[Array, Array]:
        """Temperatures (S,) and a subgradient d T / d u, shape (S, S), of the true rollout."""
        u = np.asarray(u_kwh, dtype=np.float64)
        n = self.n_steps
        delta = np.zeros(n)
        d_delta = np.zeros((n, n))
        for s, stack in enumerate(self.stacks):
            e = self.expressions[s]
            value, grad = stack.value_and_gradient(self.step_features(s, delta, u))
            delta[s] = value
            d_features = e[:, 1 : 1 + n] @ d_delta + e[:, 1 + n :] * self.step_periods[None, :]
            d_delta[s] = grad @ d_features
        return self.initial_temperature_c + np.cumsum(delta), np.cumsum(d_delta, axis=0)

    def end_temperature_c(self, u_kwh: Array) -> Array:
        """The true rollout (:meth:`rollout`): how plans are judged."""
        return self.rollout(u_kwh)


class SolveStatus(StrEnum):
    """One status set for every solver."""

    OPTIMAL = "optimal"  # globally optimal, proven by the certificate within its tolerance
    FEASIBLE = "feasible"  # a plan without such a proof (COBYLA; an exact solver: see its gap)
    TIME_LIMIT = "time_limit"  # stopped at the time limit; a plan is returned if one was found
    INFEASIBLE = "infeasible"
    ERROR = "error"


@dataclass(frozen=True)
class Certificate:
    """The evidence behind a status, computed by the solver itself from the unscaled problem.

    lower_bound : a proven lower bound on the optimal cost of the MPC problem
    gap : the plan's cost minus lower_bound (>= 0 up to rounding); OPTIMAL only within tolerance
    method : "no heat, monotone rollout", "epigraph QP" or "branch and bound"
    nodes : relaxations solved to prove it (0 for the monotone argument)
    primal_objective, duality_gap, primal_residual, dual_residual : of the root relaxation (the
        epigraph QP over the whole input box) at the backend's point: its objective, that minus
        the certified bound, the largest constraint or bound violation, and the infinity norm of
        the stationarity residual ``P x + q + A^T y + y_bounds`` (the bound is valid regardless);
        NaN where no QP was solved, zero for the monotone argument
    """

    primal_objective: float
    duality_gap: float
    primal_residual: float
    dual_residual: float
    lower_bound: float = float("nan")
    gap: float = float("nan")
    method: str = ""
    nodes: int = 0

    @property
    def relative_gap(self) -> float:
        """gap relative to the plan's cost (lower_bound + gap); 0 when there is no gap."""
        if not self.gap > 0.0:
            return 0.0
        cost = abs(self.lower_bound + self.gap)
        return self.gap / cost if cost > 0.0 else float("inf")


@dataclass(frozen=True)
class MPCSolution:
    """What a solver returns; the trajectory is always the true rollout of ``u_kwh``.

    u_kwh : shape (S,), heat per base period in each step, kWh (within the input bounds)
    room_temperature_c : shape (S,), true rollout of u_kwh, C
    slack_k : shape (S,), minimal comfort slack of that rollout, K
    cost : the objective at (u_kwh, slack_k)
    solver_slack_k : shape (S,), the slack as the solver itself returned it (its epigraph or
        penalty variables); the true rollout should stay inside the band widened by it
    """

    solver: str
    status: SolveStatus
    u_kwh: Array
    room_temperature_c: Array
    slack_k: Array
    cost: float
    solve_time_s: float
    iterations: int = 0
    certificate: Certificate | None = None
    message: str = ""
    solver_slack_k: Array | None = None

    def band_violation_k(self, problem: MPCProblem) -> float:
        """Largest excursion of the true rollout outside the band widened by the solver's slack."""
        if not self.has_plan:
            return float("nan")
        eps = self.slack_k if self.solver_slack_k is None else self.solver_slack_k
        t = self.room_temperature_c
        over = t - (problem.upper_c + eps)
        under = (problem.lower_c - eps) - t if problem.settings.enforce_lower_bound else over * 0
        return float(max(0.0, np.max(over), np.max(under)))

    @property
    def has_plan(self) -> bool:
        return self.u_kwh.size > 0 and bool(np.all(np.isfinite(self.u_kwh)))

    def duty(self, settings: MPCSettings) -> float:
        """Valve duty cycle in [0, 1] from the first input (the rule of
        :func:`models.room.valve.duty_from_heat`); 0 when there is no plan."""
        if not self.has_plan:
            return 0.0
        return duty_from_heat(float(self.u_kwh[0]), settings.mode, settings.max_heat_kwh)


def solution_from_plan(
    problem: MPCProblem,
    solver: str,
    status: SolveStatus,
    u_kwh: Array,
    solve_time_s: float,
    **extra: object,
) -> MPCSolution:
    """Clip ``u_kwh`` to the input bounds and judge it on the true rollout."""
    u_min, u_max = problem.settings.input_bounds_kwh
    u = np.clip(np.asarray(u_kwh, dtype=np.float64), u_min, u_max)
    temperature, slack, cost = problem.evaluate(u)
    return MPCSolution(solver, status, u, temperature, slack, cost, solve_time_s, **extra)  # type: ignore[arg-type]


def no_plan(
    problem: MPCProblem, solver: str, status: SolveStatus, solve_time_s: float, message: str
) -> MPCSolution:
    """A result without a plan (the caller falls back)."""
    empty = np.zeros(0)
    return MPCSolution(
        solver, status, empty, empty, empty, float("nan"), solve_time_s, message=message
    )
