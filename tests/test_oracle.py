"""The oracle: its rollout is the simulated room's own, its QP optimum is the brute-force optimum,
no random plan beats it, and its duty delivers the planned heat; on a population of rooms."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from models.control.comfort import ComfortBand
from models.control.mpc import MPCSettings, SolveStatus
from models.control.oracle import (
    MAX_REGIME_ITERATIONS,
    W_PER_KWH_PER_PERIOD,
    Exogenous,
    OracleProblem,
    solve_oracle,
)
from models.room.plant import Room, RoomParameters, RoomState, WeatherSample
from models.room.valve import ValveCommand
from models.timebase import parse_utc
from models.weather.synthetic import synthetic_weather

Weather = Callable[[int], tuple[float, float]]
SUMMER = "2021-07-10T16:00:00Z"  # 18:00 local: the sun still on the facade
SUMMER_NOON = "2021-07-10T09:00:00Z"
WINTER = "2021-01-12T05:00:00Z"


def _weather(t0_s: int, seed: int) -> Weather:
    series = synthetic_weather(t0_s - 86400, 3, seed)

    def sample(t: int) -> tuple[float, float]:
        i = (t - series.start_s) // 60
        return float(series.ambient_temperature_c[i]), float(series.solar_irradiance_w_m2[i])

    return sample


def _room(rng: np.random.Generator) -> RoomParameters:
    """A room drawn around UMAR's: every capacity, conductance and gain within x0.6 .. x1.6."""
    base = RoomParameters()
    keys = ("air_capacity_j_k", "mass_capacity_j_k", "air_to_outside_w_k", "air_to_mass_w_k",
            "mass_to_outside_w_k", "air_to_neighbor_w_k", "solar_aperture_m2",
            "internal_gain_w", "panel_conductance_w_k", "neighbor_capacity_j_k",
            "neighbor_to_outside_w_k", "neighbor_conditioning_w_k", "neighbor_max_power_w")
    values = {k: getattr(base, k) * float(rng.uniform(0.6, 1.6)) for k in keys}
    values["panel_to_air_fraction"] = float(rng.uniform(0.2, 0.7))
    values["solar_to_air_fraction"] = float(rng.uniform(0.3, 0.7))
    air_ua = (values["air_to_outside_w_k"] + values["air_to_mass_w_k"]
              + values["air_to_neighbor_w_k"] + values["panel_conductance_w_k"])
    values["substeps"] = max(4, math.ceil(60 * air_ua / values["air_capacity_j_k"]) + 1)
    return replace(base, **values)


def _plant(params: RoomParameters, state: RoomState, mode: str, t0_s: int,
           periods: tuple[int, ...], u_kwh: np.ndarray, weather: Weather,
           factor: Callable[[int], float] | None = None) -> np.ndarray:
    """The simulated room itself under the constant panel powers of u (the valve's open share
    of every minute chosen for that power at the minute's start)."""

    class Blinds:
        def solar_gain_factor(self, t: int) -> float:
            return 1.0 if factor is None else factor(t)

    room = Room(replace(params, mode=mode), initial=state, blinds=Blinds())  # type: ignore[arg-type]
    supply = params.supply_cooling_c if mode == "cooling" else params.supply_heating_c
    t, ends = t0_s, []
    for k, p in enumerate(periods):
        power_w = u_kwh[k] * W_PER_KWH_PER_PERIOD
        for _ in range(20 * p):
            share = power_w / (params.panel_conductance_w_k * (supply - room.state.air_c))
            assert 0.0 <= share <= 1.0, share
            room.step(share, WeatherSample(*weather(t)), t)
            t += 60
        ends.append(room.state.air_c)
    return np.array(ends)


def _problem(params: RoomParameters, state: RoomState, mode: str, start: str, seed: int,
             periods: tuple[int, ...] = (1, 1, 1, 9, 9), band: ComfortBand | None = None,
             factor: Callable[[int], float] | None = None,
             max_heat_kwh: float = 0.4) -> tuple[OracleProblem, Weather]:
    t0 = parse_utc(start)
    weather = _weather(t0, seed)
    minutes = 20 * sum(periods)
    exogenous = Exogenous.from_functions(params, t0, minutes, weather, factor)
    problem = OracleProblem.build(params, state, mode, band or ComfortBand(),  # type: ignore[arg-type]
                                  MPCSettings(max_heat_kwh=max_heat_kwh), exogenous, periods)
    return problem, weather


def _feasible(problem: OracleProblem, u: np.ndarray) -> bool:
    _, mean = problem.rollout(u)
    cap = problem.capacity_kwh_per_k * (problem.supply_c - mean)
    return bool(np.all(u / np.where(cap == 0, np.nan, cap) <= 1.0 + 1e-12))


@pytest.mark.parametrize("case", range(8))
def test_the_rollout_is_the_simulated_rooms_own(case: int) -> None:
    rng = np.random.default_rng(100 + case)
    params = _room(rng)
    mode = "cooling" if case % 2 == 0 else "heating"
    start = SUMMER if mode == "cooling" else WINTER
    state = RoomState(*(float(x) for x in rng.uniform(21.5, 25.5, 3)))

    def blinds(t: int) -> float:
        return 4.0 if (t // 3600) % 3 == 0 else 1.0  # a factor that changes within the horizon

    problem, weather = _problem(params, state, mode, start, case, factor=blinds)
    lo, hi = problem.input_bounds_kwh()
    # inside the capacity, so that a constant power exists in every minute (at full capacity the
    # open valve's power follows the air temperature, and only its mean is the plan's)
    u = 0.7 * problem.within_capacity(rng.uniform(lo, hi, problem.n_steps))
    predicted, _ = problem.rollout(u)
    actual = _plant(params, state, mode, problem.exogenous.start_s,
                    tuple(problem.step_periods.tolist()), u, weather, blinds)
    # the test's constant power differs within each minute (the open share is set at its start)
    np.testing.assert_allclose(predicted, actual, atol=5e-3)
    # without the panels nothing is emulated: the same arithmetic, to rounding
    free, _ = problem.rollout(np.zeros(problem.n_steps))
    np.testing.assert_allclose(free, _plant(params, state, mode, problem.exogenous.start_s,
                                            tuple(problem.step_periods.tolist()),
                                            np.zeros(problem.n_steps), weather, blinds),
                               atol=1e-9)


def _brute_force(problem: OracleProblem) -> float:
    """The smallest true cost on a grid over the two inputs, refined twice around its best."""
    lo, hi = problem.input_bounds_kwh()
    best, centre, half = math.inf, np.array([0.5 * (lo + hi)] * 2), 0.5 * (hi - lo)
    for points in (25, 11, 11, 11, 11, 11, 11, 11):
        axis = [np.clip(np.linspace(c - half, c + half, points), lo, hi) for c in centre]
        for a in axis[0]:
            for b in axis[1]:
                u = np.array([a, b])
                if not _feasible(problem, u):
                    continue
                cost = problem.evaluate(u)[2]
                if cost < best:
                    best, centre = cost, u
        half *= 2.5 / (points - 1)
    return best


@pytest.mark.parametrize(("mode", "start", "air_c", "lower_c"), [
    ("cooling", SUMMER, 25.1, 22.0),  # the upper bound binds: cool just enough
    ("cooling", SUMMER_NOON, 25.3, 22.0),  # out of reach at full capacity: slack is priced
    ("heating", WINTER, 22.0, 22.3),  # the lower bound binds: heat just enough
])
def test_the_qp_optimum_is_the_brute_force_optimum(mode: str, start: str, air_c: float,
                                                   lower_c: float) -> None:
    params = RoomParameters()
    band = ComfortBand(lower_c=lower_c)
    state = RoomState(air_c, air_c - 0.6, 24.0 if mode == "cooling" else 21.5)
    problem, _ = _problem(params, state, mode, start, 3, periods=(1, 2), band=band)
    solution = solve_oracle(problem)
    assert solution.status is SolveStatus.OPTIMAL, solution.message
    brute = _brute_force(problem)
    assert solution.cost <= brute + 1e-9
    assert brute <= solution.cost * (1 + 1e-3) + 1e-4
    lo, hi = problem.input_bounds_kwh()
    assert lo < solution.u_kwh.min() - 1e-6 or solution.u_kwh.max() < hi - 1e-6  # not trivial
    assert solution.cost == pytest.approx(problem.evaluate(solution.u_kwh)[2], rel=1e-9,
                                          abs=1e-9)


@pytest.mark.parametrize("case", range(6))
def test_no_random_plan_beats_the_oracle(case: int) -> None:
    rng = np.random.default_rng(200 + case)
    params = _room(rng)
    mode = "cooling" if case % 3 else "heating"
    start = SUMMER if mode == "cooling" else WINTER
    centre = 24.5 if mode == "cooling" else 22.2
    state = RoomState(*(float(x) for x in centre + rng.normal(0.0, 0.6, 3)))
    problem, _ = _problem(params, state, mode, start, 10 + case)
    solution = solve_oracle(problem)
    assert solution.status is SolveStatus.OPTIMAL, solution.message
    assert 1 <= solution.iterations <= MAX_REGIME_ITERATIONS
    lo, hi = problem.input_bounds_kwh()
    costs = [problem.evaluate(problem.within_capacity(rng.uniform(lo, hi, problem.n_steps)))[2]
             for _ in range(30)]
    costs += [problem.evaluate(problem.within_capacity(np.full(problem.n_steps, v)))[2]
              for v in (lo, hi)]
    assert solution.cost <= min(costs) + 1e-9


@pytest.mark.parametrize(("mode", "start", "air_c"), [("cooling", SUMMER, 24.2),
                                                      ("heating", WINTER, 22.05)])
def test_the_first_duty_delivers_the_planned_heat(mode: str, start: str, air_c: float) -> None:
    params = RoomParameters(mode=mode)  # type: ignore[arg-type]
    state = RoomState(air_c, air_c - 0.5, 24.0 if mode == "cooling" else 21.5)
    problem, weather = _problem(params, state, mode, start, 3)
    solution = solve_oracle(problem)
    assert 0.05 < solution.duty < 0.95, solution.duty  # a real pulse, not a fully open valve

    def run(period_s: int) -> tuple[float, float]:
        room = Room(params, initial=state)
        command = ValveCommand(solution.duty, period_s)
        t, heat = problem.exogenous.start_s, 0.0
        for _ in range(20):
            heat += room.step(command.open_fraction(t, t + 60), WeatherSample(*weather(t)),
                              t).heat_energy_kwh
            t += 60
        return heat, room.state.air_c

    heat, end_c = run(60)
    assert heat == pytest.approx(solution.u_kwh[0], rel=3e-3)
    assert end_c == pytest.approx(solution.room_temperature_c[0], abs=5e-3)
    # the MPC's 1200 s pulse delivers the heat too, but the end of the period misses the plan
    heat_1200, end_1200 = run(1200)
    assert heat_1200 == pytest.approx(solution.u_kwh[0], rel=0.05)
    assert abs(end_1200 - solution.room_temperature_c[0]) > 10 * abs(
        end_c - solution.room_temperature_c[0])


def test_the_neighbour_crossing_its_setpoint_is_followed() -> None:
    params = RoomParameters()
    # the living room just below its cooling setpoint (24 C): its panels switch on on the way
    state = RoomState(25.0, 24.6, params.neighbor_setpoint_cooling_c - 0.05)
    problem, weather = _problem(params, state, "cooling", SUMMER, 5)
    rollout = problem.affine(np.zeros(problem.n_steps))
    assert len(set(rollout.regimes)) > 1
    solution = solve_oracle(problem)
    actual = _plant(params, state, "cooling", problem.exogenous.start_s,
                    tuple(problem.step_periods.tolist()), solution.u_kwh, weather)
    np.testing.assert_allclose(solution.room_temperature_c, actual, atol=2e-3)


def test_bad_problems_are_refused() -> None:
    params = RoomParameters()
    problem, _ = _problem(params, RoomState(24.0, 24.0, 24.0), "cooling", SUMMER, 1)
    with pytest.raises(ValueError, match="minutes"):
        replace(problem, step_periods=np.array([1, 1], dtype=np.int64),
                lower_c=problem.lower_c[:2], upper_c=problem.upper_c[:2])
    with pytest.raises(ValueError, match="finite"):
        replace(problem, state=RoomState(math.nan, 24.0, 24.0))
    with pytest.raises(ValueError, match="solar_factor"):
        Exogenous(0, np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="inputs"):
        problem.affine(np.zeros(2))
