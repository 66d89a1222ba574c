"""The decision step: checks in order, the MPC's first move as the duty, and the same rollout
window as the training and validation path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.control.comfort import ComfortBand
from models.control.decision import (
    Decision,
    DecisionSettings,
    GridHistory,
    RoomModel,
    Snapshot,
    covers,
    decide,
    rollout_window,
)
from models.control.mpc import MPCProblem, MPCSettings, MPCSolution, SolveStatus, no_plan
from models.control.solvers import solve
from models.icnn.features import BaseGrid
from models.icnn.rollout import Horizon, RolloutWindow
from models.room.thermostat import Thermostat
from models.timebase import BASE_PERIOD_S
from models.weather.forecast import WeatherForecast

from mpc_cases import T0_S, horizon

SETTINGS = DecisionSettings(ComfortBand(), MPCSettings(max_heat_kwh=0.25, time_limit_s=10.0))


def _grid(n: int, rng: np.random.Generator, start_s: int = T0_S - 40 * BASE_PERIOD_S) -> BaseGrid:
    k = np.arange(n)
    return BaseGrid(
        start_s=start_s,
        room_temperature_c=24.0 + 0.5 * np.sin(k / 9.0) + rng.normal(0, 0.05, n),
        neighbor_temperature_c=23.5 + rng.normal(0, 0.2, n),
        ambient_temperature_c=22.0 + 6.0 * np.sin(k / 11.0),
        solar_irradiance_w_m2=np.clip(400.0 * np.sin(k / 12.0), 0.0, None),
        heat_energy_kwh=np.zeros(n),
    )


def _history_and_forecast(grid: BaseGrid, i0: int, f: int) -> tuple[GridHistory, WeatherForecast]:
    """The grid as the service sees it at instant i0: table rows up to t0, a perfect forecast."""
    # the service's history stamps irradiance by the end of its interval (the table's rule)
    solar_ending = np.concatenate([[np.nan], grid.solar_irradiance_w_m2[:i0]])
    history = GridHistory(
        int(grid.time_s[i0]),
        grid.room_temperature_c[: i0 + 1],
        grid.neighbor_temperature_c[: i0 + 1],
        grid.ambient_temperature_c[: i0 + 1],
        solar_ending,
    )
    forecast = WeatherForecast(
        grid.time_s[i0 + 1 : i0 + f + 1],
        grid.ambient_temperature_c[i0 + 1 : i0 + f + 1],
        grid.solar_irradiance_w_m2[i0 : i0 + f],
        BASE_PERIOD_S,
    )
    return history, forecast


def _snapshot(history: GridHistory, forecast: WeatherForecast | None, **kw: object) -> Snapshot:
    args: dict[str, object] = {
        "time_s": history.end_s,
        "history": history,
        "room_temperature_c": float(history.room_temperature_c[-1]),
        "forecast": forecast,
        "supply_mode": "cooling",
    }
    args.update(kw)
    return Snapshot(**args)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def hz() -> Horizon:
    return horizon("picnn", np.random.default_rng(3))


def test_the_window_is_the_one_the_training_path_builds(hz: Horizon) -> None:
    rng = np.random.default_rng(0)
    grid = _grid(120, rng)
    i0 = 40
    history, forecast = _history_and_forecast(grid, i0, hz.forecast_periods)
    live = rollout_window(history, forecast, history.end_s, hz)
    offline = RolloutWindow.from_grid(grid, hz, np.array([i0]))
    for name in ("start_s", "room_history_c", "neighbor_c", "ambient_c", "solar_w_m2"):
        np.testing.assert_array_equal(getattr(live, name), getattr(offline, name), err_msg=name)


def test_the_first_move_of_the_optimal_plan_becomes_the_duty(hz: Horizon) -> None:
    rng = np.random.default_rng(1)
    grid = _grid(120, rng)
    history, forecast = _history_and_forecast(grid, 40, hz.forecast_periods)
    decision = decide(_snapshot(history, forecast), RoomModel(hz), SETTINGS, Thermostat())
    window = rollout_window(history, forecast, history.end_s, hz)
    direct = solve(MPCProblem.build(hz, window, SETTINGS.comfort, SETTINGS.mpc))
    assert decision.mode == "mpc" and decision.degraded is None
    assert decision.duty == pytest.approx(
        min(1.0, max(0.0, -direct.u_kwh[0] / SETTINGS.mpc.max_heat_kwh)), abs=1e-9
    )
    assert decision.plan is not None
    np.testing.assert_allclose(decision.plan.room_temperature_c, direct.room_temperature_c)
    assert decision.plan.step_end_s[-1] == history.end_s + 7 * 3600
    assert decision.reason == f"mpc: {direct.status.value}"


def _free_floating(hz: Horizon) -> tuple[GridHistory, WeatherForecast, np.ndarray]:
    """A history and forecast, and the room's rollout there without heat (free-floating), C."""
    grid = _grid(120, np.random.default_rng(2))
    history, forecast = _history_and_forecast(grid, 40, hz.forecast_periods)
    window = rollout_window(history, forecast, history.end_s, hz)
    problem = MPCProblem.build(hz, window, SETTINGS.comfort, SETTINGS.mpc)
    return history, forecast, problem.rollout(np.zeros(hz.n_steps))


def test_in_heating_the_duty_follows_positive_heat(hz: Horizon) -> None:
    history, forecast, free = _free_floating(hz)
    # a lower bound just above the free-floating room: some heat is needed, and enough exists
    lower = float(free.max()) + 0.02
    cold = ComfortBand(lower_c=lower, upper_day_c=lower + 5.0, upper_night_c=lower + 5.0)
    settings = DecisionSettings(cold, SETTINGS.mpc)
    decision = decide(_snapshot(history, forecast, supply_mode="heating"), RoomModel(hz),
                      settings, Thermostat(cold))
    assert decision.mode == "mpc"
    assert decision.plan is not None and decision.plan.u_kwh[0] > 0
    assert decision.duty == pytest.approx(min(1.0, decision.plan.u_kwh[0] / 0.25))


def test_a_planning_margin_heats_where_the_band_alone_needs_none(hz: Horizon) -> None:
    history, forecast, free = _free_floating(hz)
    lower = float(free.min()) - 0.05  # the free-floating room meets this band by 0.05 K
    upper = float(free.max()) + 20.0  # far above what full heat reaches
    band = ComfortBand(lower_c=lower, upper_day_c=upper, upper_night_c=upper)
    plans = {}
    for margin_k in (0.0, 0.1):
        settings = DecisionSettings(band.tightened(margin_k), SETTINGS.mpc)
        decision = decide(_snapshot(history, forecast, supply_mode="heating"), RoomModel(hz),
                          settings, Thermostat(band))
        assert decision.mode == "mpc" and decision.plan is not None
        plans[margin_k] = decision.plan
    assert max(plans[0.0].u_kwh) == 0.0  # the trivial optimum: no heat
    assert max(plans[0.1].u_kwh) > 0.0
    assert min(plans[0.1].room_temperature_c) >= lower + 0.1 - 1e-6


def test_checks_come_in_order_and_each_says_why(hz: Horizon) -> None:
    rng = np.random.default_rng(4)
    history, forecast = _history_and_forecast(_grid(120, rng), 40, hz.forecast_periods)
    model = RoomModel(hz)
    override = decide(_snapshot(history, forecast, override_reason="maintenance",
                                signal_problems=("x",)), model, SETTINGS, Thermostat())
    assert (override.mode, override.reason) == ("thermostat", "override: maintenance")
    off = decide(_snapshot(history, forecast, supply_mode="off"), model, SETTINGS, Thermostat())
    assert (off.mode, off.duty, off.reason) == ("mpc", 0.0, "supply off: valve closed")
    no_model = decide(_snapshot(history, forecast), None, SETTINGS, Thermostat())
    assert (no_model.mode, no_model.reason) == ("thermostat", "no model loaded")
    stale = decide(_snapshot(history, forecast, signal_problems=("room_temperature 5.0 min old",
                                                                 "solar_irradiance missing")),
                   model, SETTINGS, Thermostat())
    assert stale.mode == "thermostat"
    assert stale.reason == "signals: room_temperature 5.0 min old; solar_irradiance missing"


def test_the_thermostat_decides_with_its_hysteresis() -> None:
    rng = np.random.default_rng(5)
    history, _ = _history_and_forecast(_grid(60, rng), 40, 1)
    thermostat = Thermostat()
    hot = decide(_snapshot(history, None, room_temperature_c=30.0), None, SETTINGS, thermostat)
    assert hot.duty == 1.0
    # between the thresholds the valve stays as it was
    _, upper = SETTINGS.comfort.bounds(history.end_s)
    mid = float(upper) - 0.5 - 0.25
    assert decide(_snapshot(history, None, room_temperature_c=mid), None, SETTINGS,
                  thermostat).duty == 1.0
    assert decide(_snapshot(history, None, room_temperature_c=15.0), None, SETTINGS,
                  thermostat).duty == 0.0


def test_short_history_warms_up_and_short_gaps_are_filled(hz: Horizon) -> None:
    rng = np.random.default_rng(6)
    grid = _grid(120, rng)
    history, forecast = _history_and_forecast(grid, 40, hz.forecast_periods)
    need = hz.history_periods  # 24 periods: 8 h for the 180-minute steps that start at 1 h
    room = history.room_temperature_c.copy()
    room[: len(room) - 17] = np.nan  # 16 periods known before t0: 5.3 h
    short = GridHistory(history.end_s, room, history.neighbor_temperature_c,
                        history.ambient_temperature_c, history.solar_irradiance_w_m2)
    d = decide(_snapshot(short, forecast), RoomModel(hz), SETTINGS, Thermostat())
    assert d.mode == "thermostat"
    assert d.reason == f"warming up: 5.3 h of {need / 3:.1f} h history"
    gappy_room = history.room_temperature_c.copy()
    gappy_room[-10:-7] = np.nan  # one hour missing inside the window: interpolated
    gappy = GridHistory(history.end_s, gappy_room, history.neighbor_temperature_c,
                        history.ambient_temperature_c, history.solar_irradiance_w_m2)
    assert decide(_snapshot(gappy, forecast), RoomModel(hz), SETTINGS, Thermostat()).mode == "mpc"
    gappy_room[-11:-7] = np.nan  # 80 minutes: not interpolated
    d = decide(_snapshot(gappy, forecast), RoomModel(hz), SETTINGS, Thermostat())
    assert d.mode == "thermostat" and d.reason == f"warming up: 2.0 h of {need / 3:.1f} h history"


def test_a_gap_at_t0_is_not_filled_however_short(hz: Horizon) -> None:
    rng = np.random.default_rng(6)
    history, forecast = _history_and_forecast(_grid(120, rng), 40, hz.forecast_periods)
    room = history.room_temperature_c.copy()
    room[-1] = np.nan  # nothing after it to interpolate towards: the history ends unknown
    latest_missing = GridHistory(history.end_s, room, history.neighbor_temperature_c,
                                 history.ambient_temperature_c, history.solar_irradiance_w_m2)
    d = decide(_snapshot(latest_missing, forecast, room_temperature_c=24.0), RoomModel(hz),
               SETTINGS, Thermostat())
    assert d.mode == "thermostat"
    assert d.reason == f"warming up: 0.0 h of {hz.history_periods / 3:.1f} h history"


def test_a_forecast_short_of_the_horizon_runs_the_mpc_on_persistence(hz: Horizon) -> None:
    rng = np.random.default_rng(7)
    grid = _grid(200, rng)
    history, forecast = _history_and_forecast(grid, 100, hz.forecast_periods)
    short = WeatherForecast(forecast.time_s[:10], forecast.ambient_temperature_c[:10],
                            forecast.solar_irradiance_w_m2[:10], BASE_PERIOD_S)
    assert covers(forecast, history.end_s, hz) and not covers(short, history.end_s, hz)
    for given in (short, None):
        d = decide(_snapshot(history, given), RoomModel(hz), SETTINGS, Thermostat())
        assert (d.mode, d.degraded) == ("mpc", "persistence forecast")


def test_a_solver_without_a_plan_hands_over_to_the_thermostat(hz: Horizon) -> None:
    rng = np.random.default_rng(8)
    history, forecast = _history_and_forecast(_grid(120, rng), 40, hz.forecast_periods)

    def failing(problem: MPCProblem, solver: str) -> MPCSolution:
        return no_plan(problem, solver, SolveStatus.TIME_LIMIT, 10.0, "time limit of 10 s")

    def wild(problem: MPCProblem, solver: str) -> MPCSolution:
        good = solve(problem, solver)
        t = good.room_temperature_c.copy()
        t[1] = math.nan
        return MPCSolution(good.solver, good.status, good.u_kwh, t, good.slack_k, good.cost, 0.0)

    d = decide(_snapshot(history, forecast, room_temperature_c=30.0), RoomModel(hz), SETTINGS,
               Thermostat(), failing)
    assert (d.mode, d.duty) == ("thermostat", 1.0)
    assert d.reason == "solver: time_limit, no plan (time limit of 10 s)"
    d = decide(_snapshot(history, forecast), RoomModel(hz), SETTINGS, Thermostat(), wild)
    assert d.mode == "thermostat" and d.reason.startswith("solver: implausible prediction")


def test_a_decision_never_carries_a_duty_outside_0_1() -> None:
    for duty in (math.nan, math.inf, -0.1, 1.1):
        with pytest.raises(ValueError, match="duty"):
            Decision("mpc", duty, "x")


@pytest.mark.parametrize("supply", ["cooling", "heating"])
def test_the_safety_floor_holds_whatever_the_model_planned(hz: Horizon, supply: str) -> None:
    """A model that is wrong on the room (here: a plan of any first move, from a stand-in
    solver) cannot keep the valve shut with the room outside the band on the side the supply
    acts on, nor open on the other side. Inside the band the MPC's duty stands. Across room
    temperatures and planned duties: the duty is at least the thermostat's where the room is
    out on the acting side, 0 where out on the other side, the plan's first move otherwise."""
    from models.control.decision import DecisionKind, safety_floor

    band = ComfortBand()
    rng = np.random.default_rng(11)
    history, forecast = _history_and_forecast(_grid(120, rng), 40, hz.forecast_periods)
    lower, upper = (float(b[0]) for b in band.bounds(np.array([history.end_s])))
    sign = -1.0 if supply == "cooling" else 1.0
    settings = DecisionSettings(band, replace_mode(SETTINGS.mpc, supply), floor_band=band)
    acted = 0
    for duty_planned in (0.0, 0.3, 1.0):
        def planned(problem: MPCProblem, solver: str, duty: float = duty_planned) -> MPCSolution:
            good = solve(problem, solver)
            u = good.u_kwh.copy()
            u[0] = sign * duty * problem.settings.max_heat_kwh
            return MPCSolution(good.solver, good.status, u, good.room_temperature_c,
                               good.slack_k, good.cost, 0.0)

        for room_c in np.linspace(lower - 2.0, upper + 2.0, 17):
            thermostat = Thermostat(band)
            snapshot = _snapshot(history, forecast, room_temperature_c=float(room_c),
                                 supply_mode=supply)
            d = decide(snapshot, RoomModel(hz), settings, thermostat, planned)
            acting_out = room_c > upper if supply == "cooling" else room_c < lower
            other_out = room_c < lower if supply == "cooling" else room_c > upper
            would = Thermostat(band).step(float(room_c), history.end_s, supply_mode=supply)
            assert d.mode == "mpc"
            if acting_out:
                assert d.duty >= would == 1.0
            elif other_out:
                assert d.duty == 0.0
            else:
                assert d.duty == pytest.approx(duty_planned) and d.kind is DecisionKind.MPC
            if d.kind is DecisionKind.FLOOR:
                acted += 1
                assert d.reason.startswith("floor: ") and d.duty != pytest.approx(duty_planned)
            # the thermostat's own state is not stepped by the floor's look at it
            assert thermostat.step(float(room_c), history.end_s, supply_mode=supply) == would
    assert acted > 0
    # the floor holds for the cycle only: a planned shut valve with the room back inside the
    # band, however close to the edge it just was, stands
    inside = upper - 0.01 if supply == "cooling" else lower + 0.01

    def shut(problem: MPCProblem, solver: str) -> MPCSolution:
        good = solve(problem, solver)
        return MPCSolution(good.solver, good.status, np.zeros_like(good.u_kwh),
                           good.room_temperature_c, good.slack_k, good.cost, 0.0)

    d = decide(_snapshot(history, forecast, room_temperature_c=inside, supply_mode=supply),
               RoomModel(hz), settings, Thermostat(band), shut)
    assert d.kind is DecisionKind.MPC and d.duty == 0.0
    # off: the plan's duty stands whatever the room
    d = decide(_snapshot(history, forecast, room_temperature_c=upper + 2.0, supply_mode="cooling"),
               RoomModel(hz), DecisionSettings(band, SETTINGS.mpc), Thermostat(band))
    assert d.kind is DecisionKind.MPC
    assert safety_floor(0.4, _snapshot(history, forecast, room_temperature_c=math.nan),
                        band) == (0.4, None)


def replace_mode(settings: MPCSettings, mode: str) -> MPCSettings:
    from dataclasses import replace

    return replace(settings, mode=mode)  # type: ignore[arg-type]
