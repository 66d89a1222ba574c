"""The panels' shortfall: which periods show panels that cannot hold the band, and the safety
floor keeping the thermostat's duty for a day after one, on a population of room
temperatures, in both supply modes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from models.control.comfort import ComfortBand
from models.control.decision import (
    DecisionKind,
    DecisionSettings,
    GridHistory,
    RoomModel,
    Snapshot,
    decide,
)
from models.control.mpc import MPCProblem, MPCSettings, MPCSolution, SolveStatus, solution_from_plan
from models.control.shortfall import DEFAULT_MEMORY_S, latest_shortfall
from models.room.thermostat import Thermostat
from models.timebase import BASE_PERIOD_S

from mpc_cases import horizon

#: 2021-01-11 12:00 UTC, 13:00 in Zurich: day band 22..25 C all afternoon
NOON_S = 1_610_366_400
P = BASE_PERIOD_S
BAND = ComfortBand()


@pytest.mark.parametrize("supply", ["heating", "cooling"])
def test_a_shortfall_is_a_full_duty_period_that_lost_ground_outside_the_band(supply: str) -> None:
    out = -1.0 if supply == "heating" else 1.0  # the side the supply acts on
    edge = 22.0 if supply == "heating" else 25.0
    t0 = NOON_S - 6 * P
    rng = np.random.default_rng(5)
    for _ in range(200):
        start_k, move_k = rng.uniform(-1.0, 1.0), rng.uniform(-0.5, 0.5)
        duty = float(rng.choice([0.5, 0.98, 0.99, 1.0]))
        temps = {t0: edge + out * start_k, t0 + P: edge + out * (start_k + move_k)}
        found = latest_shortfall(NOON_S, {t0: duty}, temps, BAND, supply)
        expected = duty >= 0.99 and start_k > 0 and move_k > 0
        assert (found is not None) == expected, (start_k, move_k, duty)
        if found is not None:
            assert (found.time_s, found.start_c) == (t0, temps[t0])
    # remembered for the memory only, and the latest one is reported
    temps = {t0 + k * P: edge + out * (0.5 + 0.1 * k) for k in range(4)}
    duties = {t0: 1.0, t0 + P: 1.0, t0 + 2 * P: 1.0}
    assert latest_shortfall(NOON_S, duties, temps, BAND, supply).time_s == t0 + 2 * P
    assert latest_shortfall(t0 + 2 * P + DEFAULT_MEMORY_S, duties, temps, BAND,
                            supply) is not None
    assert latest_shortfall(t0 + 3 * P + DEFAULT_MEMORY_S, duties, temps, BAND,
                            supply) is None
    # a missing reading judges nothing
    assert latest_shortfall(NOON_S, {t0: 1.0}, {t0: edge + out}, BAND, supply) is None


def _history(end_s: int, temps_c: dict[int, float], n: int, default_c: float) -> GridHistory:
    times = [end_s - (n - 1 - i) * P for i in range(n)]
    room = np.array([temps_c.get(t, default_c) for t in times])
    return GridHistory(end_s, room, np.full(n, 22.0), np.full(n, 0.0), np.zeros(n))


def _planned(duty: float, sign: float):
    def solve_function(problem: MPCProblem, solver: str) -> MPCSolution:
        u = np.zeros(problem.n_steps)
        u[0] = sign * duty * problem.settings.max_heat_kwh
        return solution_from_plan(problem, solver, SolveStatus.OPTIMAL, u, 0.001)
    return solve_function


@pytest.mark.parametrize("supply", ["heating", "cooling"])
def test_for_a_day_after_a_shortfall_the_mpc_gives_at_least_the_thermostats_duty(
        supply: str) -> None:
    """An MPC that plans duty 0.2 with the room inside the band: after the panels fell short
    3 hours ago, every cycle's duty is at least the thermostat's (with its hysteresis, stepped
    cycle by cycle), for the memory only; without the shortfall, or with the memory 0, the
    MPC's duty stands."""
    hz = horizon("ficnn", np.random.default_rng(3))
    out = -1.0 if supply == "heating" else 1.0
    edge = 22.0 if supply == "heating" else 25.0
    sign = 1.0 if supply == "heating" else -1.0
    mpc = MPCSettings(mode=supply, max_heat_kwh=0.25, time_limit_s=10.0)
    settings = DecisionSettings(BAND, mpc, floor_band=BAND)
    short_s = NOON_S - 9 * P
    temps = {short_s: edge + out * 0.3, short_s + P: edge + out * 0.5}
    # the readings over the memory and more, as the controller keeps
    n = max(hz.history_periods, DEFAULT_MEMORY_S // P + 2)

    def cycle(t_s: int, room_c: float, applied: dict[int, float], thermostat: Thermostat,
              settings: DecisionSettings = settings) -> tuple[DecisionKind, float, str]:
        snapshot = Snapshot(t_s, _history(t_s, {**temps, t_s: room_c}, n, edge - out * 0.6),
                            room_c, None, supply,
                            applied_duties=tuple(applied.items()))
        d = decide(snapshot, RoomModel(hz), settings, thermostat, _planned(0.2, sign))
        return d.kind, d.duty, d.reason

    applied = {short_s: 1.0}
    thermostat = Thermostat(BAND, mode=supply)
    # inside the band, short of the thermostat's opening threshold (0.5 K inside): it opens
    kind, duty, why = cycle(NOON_S, edge - out * 0.3, applied, thermostat)
    assert (kind, duty) == (DecisionKind.FLOOR, 1.0) and "fell short" in why and "3.0 h" in why
    # between its thresholds it keeps its state: open
    assert cycle(NOON_S + P, edge - out * 0.8, applied, thermostat)[:2] == (DecisionKind.FLOOR,
                                                                             1.0)
    # past its closing threshold (1 K inside) it closes, and the MPC's duty stands
    assert cycle(NOON_S + 2 * P, edge - out * 1.1, applied, thermostat)[:2] == (
        DecisionKind.MPC, pytest.approx(0.2))
    # the memory: once it has passed since the period ended, the MPC's duty stands again
    late = short_s + P + DEFAULT_MEMORY_S
    assert cycle(late - P, edge - out * 0.3, applied, Thermostat(BAND, mode=supply))[1] == 1.0
    assert cycle(late + P, edge - out * 0.3, applied,
                 Thermostat(BAND, mode=supply))[:2] == (DecisionKind.MPC, pytest.approx(0.2))
    # no shortfall (the valve was not open throughout), or the memory off: the MPC's duty
    for other, memory in (({short_s: 0.9}, DEFAULT_MEMORY_S), (applied, 0)):
        kind, duty, _ = cycle(NOON_S, edge - out * 0.3, other, Thermostat(BAND, mode=supply),
                              replace(settings, shortfall_memory_s=memory))
        assert (kind, duty) == (DecisionKind.MPC, pytest.approx(0.2))

