"""The oracle: paper eq. 8 on the simulated room's own dynamics and true weather, solved exactly.

The bound a learned controller is measured against: the cost, comfort band, move-blocked horizon
and input bounds of :class:`models.control.mpc.MPCProblem`, with the prediction of the
resistance-capacitance room of :mod:`models.room.plant` itself (its explicit Euler sub-steps),
driven by the weather, internal gains and solar gain factor that actually happen.

``u_k`` is the heat per 20-minute base period in kWh, held over step k as a constant panel
power ``P_k = u_k * 3.6e6 / 1200`` W; with the power as the decision every temperature along the
horizon is affine in u, and the valve's capacity ``|P_k| <= K_p |T_supply - mean air of step k|``
is a linear constraint. The problem is a convex QP in (u, eps) of 2 S variables (Clarabel).
:func:`solve_oracle` re-linearises the neighbour's conditioning regimes (off, proportional,
saturated) at its own plan until they no longer change, so the plan is optimal for the pattern of
its own trajectory. The duty is the first step's power over the fully open valve's at that step's
predicted mean air temperature, clipped to [0, 1]. Approximations (constant power within a step,
the capacity at the step's mean air, the supply mode of t0 over the horizon) and their size:
``docs/backtest-and-experiment.md``, "The oracle".
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models.control.comfort import ComfortBand
from models.control.mpc import Mode, MPCSettings, PlanCost, SolveStatus
from models.room.plant import STEP_S, Room, RoomParameters, RoomState
from models.timebase import BASE_PERIOD_S

Array = NDArray[np.float64]

#: W of constant panel power per kWh of heat per base period
W_PER_KWH_PER_PERIOD = 3.6e6 / BASE_PERIOD_S
#: re-linearisations of the neighbour's regime pattern before the last plan is taken as it is
MAX_REGIME_ITERATIONS = 6
#: the paper's horizon in base periods per step: 3 x 20 min + 2 x 180 min
PAPER_STEP_PERIODS = (1, 1, 1, 9, 9)
_REGIME_OFF, _REGIME_LINEAR, _REGIME_SATURATED = 0, 1, 2


@dataclass(frozen=True, eq=False)
class Exogenous:
    """What acts on the room in every minute of the horizon, each of shape (M,).

    start_s : UTC epoch seconds of the first minute (t0)
    ambient_c : ambient temperature during the minute, C
    solar_w_m2 : global horizontal irradiance during the minute, W/m2
    solar_factor : multiplier of the solar gains (blinds; 1 when closed as usual)
    internal_w : people and appliances in the bedroom, W
    """

    start_s: int
    ambient_c: Array
    solar_w_m2: Array
    solar_factor: Array
    internal_w: Array

    def __post_init__(self) -> None:
        n = self.ambient_c.shape
        if len(n) != 1:
            raise ValueError(f"exogenous: ambient_c must be one-dimensional, got shape {n}")
        for name in ("solar_w_m2", "solar_factor", "internal_w"):
            arr = getattr(self, name)
            if arr.shape != n or not np.all(np.isfinite(arr)):
                raise ValueError(f"exogenous: {name} must hold {n[0]} finite values, got "
                                 f"shape {arr.shape}")
        if not np.all(np.isfinite(self.ambient_c)):
            raise ValueError("exogenous: ambient_c holds a non-finite value")

    @property
    def minutes(self) -> int:
        return int(self.ambient_c.shape[0])

    @classmethod
    def from_functions(
        cls,
        params: RoomParameters,
        start_s: int,
        minutes: int,
        weather: Callable[[int], tuple[float, float]],
        solar_factor: Callable[[int], float] | None = None,
    ) -> Exogenous:
        """The inputs of ``minutes`` minutes from ``start_s``.

        ``weather(t)`` gives (ambient C, irradiance W/m2) of the minute starting at t,
        ``solar_factor(t)`` its solar gain factor (default 1); the internal gains follow the
        plant's occupancy profile.
        """
        times = [start_s + STEP_S * i for i in range(minutes)]
        pairs = [weather(t) for t in times]
        schedule = Room(params)
        internal = [params.internal_gain_w
                     + (params.occupied_extra_gain_w if schedule.occupied(t) else 0.0)
                     for t in times]
        factor = [1.0 if solar_factor is None else solar_factor(t) for t in times]
        return cls(start_s, np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]),
                   np.array(factor), np.array(internal))


@dataclass(frozen=True, eq=False)
class AffineRollout:
    """Air temperatures along the horizon as affine functions of u (S,), kWh per period.

    end_c, end_gain : air at the end of every step = end_c + end_gain @ u; (S,), (S, S), C, K/kWh
    mean_c, mean_gain : mean air over every step's minutes, same shapes
    regimes : the neighbour's regime in every sub-step (0 off, 1 proportional, 2 saturated)
    """

    end_c: Array
    end_gain: Array
    mean_c: Array
    mean_gain: Array
    regimes: bytes


@dataclass(frozen=True)
class OracleSolution:
    """The oracle's plan and how it was found.

    u_kwh : shape (S,), heat per base period in every step, kWh
    room_temperature_c : shape (S,), the room's air at the end of every step under u_kwh, C
    mean_air_c : shape (S,), mean air over every step, C
    slack_k : shape (S,), minimal comfort slack of that trajectory, K
    cost : the MPC objective at (u_kwh, slack_k)
    duty : the first step's pulse-width duty in [0, 1]
    """

    status: SolveStatus
    u_kwh: Array
    room_temperature_c: Array
    mean_air_c: Array
    slack_k: Array
    cost: float
    duty: float
    solve_time_s: float
    iterations: int
    message: str = ""


@dataclass(frozen=True, eq=False)
class OracleProblem(PlanCost):
    """One instance of paper eq. 8 with the room's true dynamics.

    params : the room
    state : its node temperatures at t0 (``exogenous.start_s``)
    mode : "cooling" or "heating" over the whole horizon
    step_periods : shape (S,), base periods per step (move blocking)
    lower_c, upper_c : shape (S,), comfort bounds at the end of every step, C
    settings : weights and input bounds (its ``mode`` is ignored: ``mode`` decides)
    exogenous : the minutes of the horizon, exactly ``sum(step_periods) * 20`` of them
    """

    params: RoomParameters
    state: RoomState
    mode: Mode
    step_periods: NDArray[np.int64]
    lower_c: Array
    upper_c: Array
    settings: MPCSettings
    exogenous: Exogenous

    def __post_init__(self) -> None:
        s = self.step_periods.shape
        if len(s) != 1 or s[0] == 0 or np.any(self.step_periods < 1):
            raise ValueError(f"oracle: step_periods must be positive counts, got "
                             f"{self.step_periods!r}")
        need = int(self.step_periods.sum()) * BASE_PERIOD_S // STEP_S
        if self.exogenous.minutes != need:
            raise ValueError(f"oracle: the horizon has {need} minutes, the exogenous inputs "
                             f"{self.exogenous.minutes}")
        for name in ("lower_c", "upper_c"):
            arr = getattr(self, name)
            if arr.shape != s or not np.all(np.isfinite(arr)):
                raise ValueError(f"oracle: {name}: expected {s[0]} finite values, got {arr!r}")
        if self.mode not in ("cooling", "heating"):
            raise ValueError(f"oracle: mode must be cooling or heating, got {self.mode!r}")
        x = (self.state.air_c, self.state.mass_c, self.state.neighbor_c)
        if not all(math.isfinite(v) for v in x):
            raise ValueError(f"oracle: the room state must be finite, got {x}")

    @classmethod
    def build(
        cls,
        params: RoomParameters,
        state: RoomState,
        mode: Mode,
        comfort: ComfortBand,
        settings: MPCSettings,
        exogenous: Exogenous,
        step_periods: Sequence[int] = PAPER_STEP_PERIODS,
    ) -> OracleProblem:
        """The problem with comfort bounds from ``comfort`` at the end of every step."""
        periods = np.asarray(step_periods, dtype=np.int64)
        ends = exogenous.start_s + BASE_PERIOD_S * np.cumsum(periods)
        lower, upper = comfort.bounds(ends)
        return cls(params, state, mode, periods, lower, upper, settings, exogenous)

    # -- the room --------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return int(self.step_periods.shape[0])

    @property
    def supply_c(self) -> float:
        p = self.params
        return p.supply_cooling_c if self.mode == "cooling" else p.supply_heating_c

    @property
    def capacity_kwh_per_k(self) -> float:
        """Heat per base period of the fully open valve per kelvin of T_supply - T_air, kWh/K."""
        return self.params.panel_conductance_w_k / W_PER_KWH_PER_PERIOD

    def affine(self, u_nominal_kwh: Array) -> AffineRollout:
        """The rollout as an affine function of u, with the neighbour's regimes of the trajectory
        of ``u_nominal_kwh`` (S,); at u = u_nominal it is the true rollout."""
        p = self.params
        n = self.n_steps
        u_nom = np.asarray(u_nominal_kwh, dtype=np.float64)
        if u_nom.shape != (n,) or not np.all(np.isfinite(u_nom)):
            raise ValueError(f"oracle: expected {n} finite inputs, got {u_nominal_kwh!r}")
        dt = STEP_S / p.substeps
        ka, km, kn = dt / p.air_capacity_j_k, dt / p.mass_capacity_j_k, dt / p.neighbor_capacity_j_k
        ua_ao, ua_am, ua_mo = p.air_to_outside_w_k, p.air_to_mass_w_k, p.mass_to_outside_w_k
        ua_an, ua_no = p.air_to_neighbor_w_k, p.neighbor_to_outside_w_k
        n_k, n_max = p.neighbor_conditioning_w_k, p.neighbor_max_power_w
        if self.mode == "cooling":
            n_set, n_sign = p.neighbor_setpoint_cooling_c, -1.0
        else:
            n_set, n_sign = p.neighbor_setpoint_heating_c, 1.0
        base = np.array([
            [1.0 - ka * (ua_ao + ua_am + ua_an), ka * ua_am, ka * ua_an],
            [km * ua_am, 1.0 - km * (ua_mo + ua_am), 0.0],
            [kn * ua_an, 0.0, 1.0 - kn * (ua_no + ua_an)],
        ])
        linear = base.copy()
        linear[2, 2] -= kn * n_k
        matrices = (base, linear, base)
        conditioning_const = (0.0, n_k * n_set, n_sign * n_max)
        panel = W_PER_KWH_PER_PERIOD * np.array(
            [ka * p.panel_to_air_fraction, km * (1.0 - p.panel_to_air_fraction), 0.0])
        ex = self.exogenous
        minutes_of = [periods * BASE_PERIOD_S // STEP_S for periods in self.step_periods.tolist()]
        total = sum(minutes_of)
        # what the weather and the occupants add per sub-step, minute by minute (M,)
        amb, ghi, factor = ex.ambient_c[:total], ex.solar_w_m2[:total], ex.solar_factor[:total]
        solar_w = p.solar_aperture_m2 * ghi * factor
        solar_air_w = p.solar_to_air_fraction * solar_w
        inflow = np.stack([
            ka * (ua_ao * amb + solar_air_w + ex.internal_w[:total]),
            km * (ua_mo * amb + solar_w - solar_air_w),
            kn * (ua_no * amb + p.neighbor_solar_aperture_m2 * ghi * factor
                  + p.neighbor_internal_gain_w)], axis=1)
        # a minute of `substeps` sub-steps in one regime, x -> A^s x + (I + A + .. A^(s-1)) b
        steps = p.substeps
        powers, sums = [], []
        for m in matrices:
            power, total_sum = np.eye(3), np.zeros((3, 3))
            for _ in range(steps):
                total_sum += power
                power = m @ power
            powers.append(power)
            sums.append(total_sum)
        minute_inflow = [(inflow + kn * np.array([0.0, 0.0, c])) @ sums[r].T
                         for r, c in enumerate(conditioning_const)]
        minute_panel = [sums[r] @ panel for r in range(3)]
        # the nominal trajectory in scalars: it decides the neighbour's regime in every sub-step
        a = [[float(v) for v in row] for row in base]
        a22 = tuple(float(m[2, 2]) for m in matrices)
        pa, pm = float(panel[0]), float(panel[1])
        n0, n1, n2 = self.state.air_c, self.state.mass_c, self.state.neighbor_c
        x = np.zeros((3, 1 + n))
        x[:, 0] = (n0, n1, n2)
        end = np.zeros((n, 1 + n))
        mean = np.zeros((n, 1 + n))
        regimes = bytearray()
        minute = 0
        for k, minutes in enumerate(minutes_of):
            acc = np.zeros(1 + n)
            u_k = float(u_nom[k])
            for _ in range(minutes):
                c_air, c_mass, c_nb = (float(v) for v in inflow[minute])
                first = -1
                same = True
                for _ in range(steps):
                    demand = n_k * (n2 - n_set) * -n_sign
                    regime = (_REGIME_OFF if demand <= 0.0 else
                              _REGIME_LINEAR if demand < n_max else _REGIME_SATURATED)
                    regimes.append(regime)
                    if first < 0:
                        first = regime
                    elif regime != first:
                        same = False
                    n0, n1, n2 = (
                        a[0][0] * n0 + a[0][1] * n1 + a[0][2] * n2 + c_air + pa * u_k,
                        a[1][0] * n0 + a[1][1] * n1 + c_mass + pm * u_k,
                        a[2][0] * n0 + a22[regime] * n2 + c_nb
                        + kn * conditioning_const[regime])
                if same:
                    x = powers[first] @ x
                    x[:, 0] += minute_inflow[first][minute]
                    x[:, 1 + k] += minute_panel[first]
                else:  # the regime changes within the minute: sub-step by sub-step
                    for regime in regimes[-steps:]:
                        x = matrices[regime] @ x
                        x[:, 0] += inflow[minute]
                        x[2, 0] += kn * conditioning_const[regime]
                        x[:, 1 + k] += panel
                acc += x[0]
                minute += 1
            end[k] = x[0]
            mean[k] = acc / minutes
        return AffineRollout(end[:, 0].copy(), end[:, 1:].copy(), mean[:, 0].copy(),
                             mean[:, 1:].copy(), bytes(regimes))

    def rollout(self, u_kwh: Array) -> tuple[Array, Array]:
        """The room's true air temperature at the end of every step and its mean over every step
        under the constant powers of ``u_kwh`` (S,), both shape (S,), C."""
        u = np.asarray(u_kwh, dtype=np.float64)
        a = self.affine(u)
        return a.end_c + a.end_gain @ u, a.mean_c + a.mean_gain @ u

    # -- the MPC's cost on this model (PlanCost) ----------------------------------------------
    def end_temperature_c(self, u_kwh: Array) -> Array:
        """The room's true air temperature at the end of every step (:meth:`rollout`), C."""
        return self.rollout(u_kwh)[0]

    def input_bounds_kwh(self) -> tuple[float, float]:
        m = self.settings.max_heat_kwh
        return (-m, 0.0) if self.mode == "cooling" else (0.0, m)

    def within_capacity(self, u_kwh: Array) -> Array:
        """``u_kwh`` (S,) clipped, step by step, to the input bounds and to what the fully open
        valve delivers at the resulting mean air temperature (the oracle's feasible set)."""
        u = np.clip(np.asarray(u_kwh, dtype=np.float64), *self.input_bounds_kwh())
        kappa = self.capacity_kwh_per_k
        for k in range(self.n_steps):
            a = self.affine(u)
            # the step's mean air is m_k + g_kk u_k + (earlier steps); solve |u_k| = cap(mean)
            rest = a.mean_c[k] + a.mean_gain[k] @ u - a.mean_gain[k, k] * u[k]
            limit = kappa * (self.supply_c - rest) / (1.0 + kappa * a.mean_gain[k, k])
            u[k] = max(u[k], limit) if self.mode == "cooling" else min(u[k], limit)
        return u

    def duty(self, u0_kwh: float, mean_air_c: float) -> float:
        """Pulse-width duty delivering ``u0_kwh`` per period at mean air ``mean_air_c``."""
        full = self.capacity_kwh_per_k * (self.supply_c - mean_air_c)
        if not (math.isfinite(u0_kwh) and full != 0.0 and u0_kwh / full > 0.0):
            return 0.0
        return float(min(1.0, u0_kwh / full))


def solve_oracle(problem: OracleProblem, time_limit_s: float = 10.0) -> OracleSolution:
    """Solve the oracle's QP exactly; re-linearise the neighbour's regimes to a fixed point.

    Never raises for a solver failure: the status says it (no plan: empty ``u_kwh``, duty 0).
    """
    started = time.perf_counter()
    n = problem.n_steps
    u = np.zeros(n)
    rollout = problem.affine(u)
    status, message = SolveStatus.ERROR, "not solved"
    iterations = 0
    for _ in range(MAX_REGIME_ITERATIONS):
        iterations += 1
        solved = _solve_qp(problem, rollout, time_limit_s)
        if solved is None:
            status, message = SolveStatus.ERROR, "the QP had no solution"
            break
        u, status, message = solved
        again = problem.affine(u)
        same = again.regimes == rollout.regimes
        rollout = again
        if same:
            break
    else:
        message = (f"{message}; the neighbour's regimes still changed after "
                   f"{MAX_REGIME_ITERATIONS} linearisations")
        status = SolveStatus.FEASIBLE if status == SolveStatus.OPTIMAL else status
    elapsed = time.perf_counter() - started
    if status not in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE):
        empty = np.zeros(0)
        return OracleSolution(status, empty, empty, empty, empty, math.nan, 0.0, elapsed,
                              iterations, message)
    temperature = rollout.end_c + rollout.end_gain @ u
    mean_air = rollout.mean_c + rollout.mean_gain @ u
    slack = problem.minimal_slack(temperature)
    cost = problem.cost(u, slack)
    duty = problem.duty(float(u[0]), float(mean_air[0]))
    return OracleSolution(status, u, temperature, mean_air, slack, cost, duty,
                          time.perf_counter() - started, iterations, message)


def _solve_qp(problem: OracleProblem, rollout: AffineRollout,
              time_limit_s: float) -> tuple[Array, SolveStatus, str] | None:
    """min ½ x'Px + q'x s.t. G x <= h over x = [u (S), eps (S)] with Clarabel."""
    import clarabel

    n = problem.n_steps
    st = problem.settings
    periods = problem.step_periods.astype(np.float64)
    eye = np.eye(n)
    zero = np.zeros((n, n))
    rows: list[Array] = []
    rhs: list[Array] = []
    # comfort: T <= T_max + eps, and T >= T_min - eps
    rows.append(np.hstack([rollout.end_gain, -eye]))
    rhs.append(problem.upper_c - rollout.end_c)
    if st.enforce_lower_bound:
        rows.append(np.hstack([-rollout.end_gain, -eye]))
        rhs.append(rollout.end_c - problem.lower_c)
    rows.append(np.hstack([zero, -eye]))
    rhs.append(np.zeros(n))
    lo, hi = problem.input_bounds_kwh()
    rows += [np.hstack([eye, zero]), np.hstack([-eye, zero])]
    rhs += [np.full(n, hi), np.full(n, -lo)]
    # capacity: |u_k| <= kappa |T_supply - mean air_k(u)|, affine in u
    kappa = problem.capacity_kwh_per_k
    capacity_rows = np.hstack([eye + kappa * rollout.mean_gain, zero])
    if problem.mode == "cooling":
        capacity = (-capacity_rows, kappa * (rollout.mean_c - problem.supply_c))
    else:
        capacity = (capacity_rows, kappa * (problem.supply_c - rollout.mean_c))
    diag = np.concatenate([2.0 * periods * st.input_weight, 2.0 * periods * st.slack_weight])
    q = np.concatenate([np.zeros(n), periods * st.slack_linear_weight])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.time_limit = float(time_limit_s)
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-9
    settings.tol_feas = 1e-9
    settings.static_regularization_constant = 1e-12
    for with_capacity in (True, False):
        g = np.vstack([*rows, capacity[0]] if with_capacity else rows)
        h = np.concatenate([*rhs, capacity[1]] if with_capacity else rhs)
        solver = clarabel.DefaultSolver(sp.diags(diag, format="csc"), q, sp.csc_matrix(g), h,
                                        [clarabel.NonnegativeConeT(h.size)], settings)
        sol = solver.solve()
        name = str(sol.status)
        if name.endswith("Solved"):
            status = SolveStatus.FEASIBLE if "Almost" in name else SolveStatus.OPTIMAL
            u = np.clip(np.asarray(sol.x)[:n], lo, hi)
            note = name if with_capacity else f"{name} without the capacity rows"
            return u, status, note
        # a room whose uncontrolled trajectory is colder than the cooling water (or warmer than
        # the heating water) makes the capacity rows infeasible; the box alone then decides
    return None
