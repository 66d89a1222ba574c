"""The comfort watchdog: what it charges the MPC with, and a controller that hands a failing MPC
to the thermostat, keeps it there across a restart, and gives the MPC back once every charged
cycle has left the window."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from models.control.comfort import ComfortBand
from models.control.decision import Decision, DecisionSettings, RoomModel, decide
from models.control.mpc import MPCProblem, MPCSolution, SolveStatus, solution_from_plan
from models.control.watchdog import ComfortWatchdog, MpcCycle
from models.room.thermostat import Thermostat
from models.timebase import BASE_PERIOD_S
from service import controller as controller_module
from service.clock import SimClock
from service.config import RoomSettings, Settings, StoreSettings
from service.inputs import REQUIRED_SENSORS
from service.runtime import Runtime
from service_harness import MemoryPublisher

from mpc_cases import random_pair_files

#: 2021-01-11 12:00 UTC, 13:00 in Zurich: day band 22..25 C
NOON_S = 1_610_366_400
P = BASE_PERIOD_S
BAND = ComfortBand()
THIRD_H = P / 3600.0


def _charge(supply: str, duty: float, room_c: float, end_s: int = NOON_S,
            watchdog: ComfortWatchdog | None = None) -> float:
    w = watchdog or ComfortWatchdog(BAND)
    cycle = MpcCycle(end_s - P, duty, supply)  # type: ignore[arg-type]
    return w.charge_kh(end_s, [cycle], {end_s: room_c})


def test_discomfort_is_charged_only_where_the_mpc_held_back_capacity() -> None:
    # heating, 1 K below the band: charged unless the valve was fully open
    assert _charge("heating", 0.0, 21.0) == pytest.approx(THIRD_H)
    assert _charge("heating", 0.5, 21.0) == pytest.approx(THIRD_H)
    assert _charge("heating", 1.0, 21.0) == 0.0
    # heating a room 0.5 K above the band is charged; a closed valve above the band is not
    assert _charge("heating", 0.2, 25.5) == pytest.approx(0.5 * THIRD_H)
    assert _charge("heating", 0.0, 25.5) == 0.0
    assert _charge("heating", 1e-7, 25.5) == 0.0  # an interior-point solver's closed valve
    # cooling mirrors it
    assert _charge("cooling", 0.3, 26.0) == pytest.approx(THIRD_H)
    assert _charge("cooling", 1.0, 26.0) == 0.0
    assert _charge("cooling", 0.4, 21.5) == pytest.approx(0.5 * THIRD_H)
    assert _charge("cooling", 0.0, 21.5) == 0.0
    # inside the band, or no measurement: nothing
    assert _charge("heating", 0.0, 23.0) == 0.0
    assert _charge("heating", 0.0, math.nan) == 0.0


def test_the_band_is_the_occupants_at_the_instant_judged() -> None:
    # 23:00 in Zurich: the night upper bound, 23 C; at noon 24 C is inside the day band
    night_end = NOON_S + 10 * 3600
    assert _charge("cooling", 0.0, 24.0, end_s=night_end) == pytest.approx(THIRD_H)
    assert _charge("cooling", 0.0, 24.0) == 0.0


def test_the_window_and_the_budget() -> None:
    w = ComfortWatchdog(BAND, budget_kh=1.0)
    now = NOON_S
    cycles = [MpcCycle(now - k * P, 0.0, "heating") for k in range(1, 80)]
    cold = {now - k * P: 21.0 for k in range(0, 80)}
    # 72 cycles end in (now - 24 h, now]: 72 x 1/3 K h
    assert w.charge_kh(now, cycles, cold) == pytest.approx(24.0)
    assert w.verdict(now, cycles[:2], cold) is None  # 2/3 K h
    reason = w.verdict(now, cycles[:3], cold)  # 1.0 K h: the budget reached
    assert reason is not None and reason.startswith("comfort watchdog:")
    assert "1.0 K h" in reason and "budget 1.0 K h" in reason
    # a cycle that ends exactly a window ago is outside it
    assert w.charge_kh(now, [MpcCycle(now - 24 * 3600 - P, 0.0, "heating")],
                       {now - 24 * 3600: 21.0}) == 0.0
    # holding: the room stays with the thermostat while any charge is left, then is released
    held = w.verdict(now, cycles[:1], cold, holding=True)
    assert held is not None and held.startswith("comfort watchdog") and "(0.33 K h left)" in held
    assert w.verdict(now, cycles[:1], cold, holding=False) is None
    assert w.verdict(now, [], cold, holding=True) is None
    with pytest.raises(ValueError, match="budget"):
        ComfortWatchdog(BAND, budget_kh=0.0)


def _no_heat(problem: MPCProblem, solver: str) -> MPCSolution:
    """A model that sees no need to heat: the failure the watchdog is for."""
    return solution_from_plan(problem, solver, SolveStatus.OPTIMAL,
                              np.zeros(problem.n_steps), 0.001)


def _room(tmp_path: Path, budget_kh: float = 2.0, safety_floor: bool = False) -> Settings:
    """A heating room; the safety floor is off by default, so that the watchdog is judged
    alone (with it on, a room out of the band never gets the MPC's shut valve)."""
    models = random_pair_files(tmp_path)
    room = RoomSettings(name="r", models=models, supply_mode="heating",
                        comfort_watchdog_kh=budget_kh, safety_floor=safety_floor)
    return Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"), rooms=[room])


def _cycle(runtime: Runtime, t0: int, room_c: float = 21.0) -> Decision:
    room = runtime.rooms["r"]
    values = {"room_temperature": room_c, "neighbor_temperature": 22.0,
              "ambient_temperature": 0.0, "solar_irradiance": 0.0}
    for name in REQUIRED_SENSORS:
        assert room.inputs.accept_sensor(name, values[name], t0 - 30, t0) is None
    decision = room.run_cycle(t0, t0 + 1.0)
    assert decision is not None
    return decision


def _start(settings: Settings, now_s: int) -> Runtime:
    runtime = Runtime.create(settings, SimClock(now_s, 1.0, 0.0, wall_time=lambda: 0.0),
                             connect=False)
    for room in runtime.rooms.values():
        room.restore(now_s)
    return runtime


def test_the_safety_floor_opens_the_valve_a_failing_mpc_keeps_shut(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The MPC of the watchdog's case (no heat, the room 1 K below the band in heating) with
    the floor on: from its first cycle every duty is the thermostat's 1.0; the floor's cycles
    are counted, and the watchdog, which judges the MPC's own duty, still takes the room after
    the same six cycles."""
    from models.control.decision import DecisionKind

    real_decide = decide
    monkeypatch.setattr(controller_module, "decide", lambda s, m, st, th: real_decide(
        s, m, st, th, _no_heat))
    t = NOON_S - 40 * P
    runtime = _start(_room(tmp_path, safety_floor=True), t)
    decisions = [_cycle(runtime, t + k * P) for k in range(40)]
    warmed = [d for d in decisions if d.kind is not DecisionKind.WARMING_UP]
    assert len(warmed) == 16 and all(d.duty == 1.0 for d in warmed)
    assert [d.kind for d in warmed] == [DecisionKind.FLOOR] * 6 + \
        [DecisionKind.COMFORT_WATCHDOG] * 10
    assert runtime.metrics.floors.labels("r")._value.get() == 6
    assert runtime.metrics.fallbacks.labels("r", "comfort_watchdog")._value.get() == 10
    runtime.store.close()


def test_between_cycles_the_floor_hands_the_room_to_the_thermostat(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same failing MPC with the room inside the band at the cycle (its duty 0 stands):
    when a reading between two cycles finds the room below the band, the thermostat's open
    valve goes out within that minute and keeps the room until the next cycle; with the room
    back inside the band there, the MPC's duty stands again."""

    from models.control.decision import DecisionKind


    real_decide = decide
    monkeypatch.setattr(controller_module, "decide", lambda s, m, st, th: real_decide(
        s, m, st, th, _no_heat))
    t = NOON_S - 40 * P
    runtime = _start(_room(tmp_path, safety_floor=True), t)
    room = runtime.rooms["r"]
    broker = MemoryPublisher()
    room.publisher = broker
    for k in range(30):  # past the warm-up, the room 0.3 K inside the band
        _cycle(runtime, t + k * P, room_c=22.3)
    t0 = t + 29 * P
    assert room.kind is DecisionKind.MPC and broker.commands[-1]["duty"] == 0.0
    for minute in range(1, 4):
        now = t0 + 60 * minute
        assert room.inputs.accept_sensor("room_temperature", 22.1 - 0.2 * minute, now - 5,
                                         now) is None
        room.run_minute(now, now)
    last = broker.commands[-3:]
    assert [(c["mode"], c["duty"], c["period_s"]) for c in last] == [("thermostat", 1.0, 60)] * 3
    assert room.kind is DecisionKind.FLOOR and room.reason.startswith("floor: 21.90 C below")
    assert runtime.metrics.floors.labels("r")._value.get() == 1
    d = _cycle(runtime, t0 + P, room_c=22.6)  # inside the band, below the closing 23.0 C
    assert d.kind is DecisionKind.MPC and d.duty == 0.0 and room.mode == "mpc"
    runtime.store.close()


def _half_heat(problem: MPCProblem, solver: str) -> MPCSolution:
    """A model that heats at half the capacity whatever the room: a 20-minute pulse open for
    its first 10 minutes."""
    u = np.full(problem.n_steps, 0.5 * problem.settings.max_heat_kwh)
    return solution_from_plan(problem, solver, SolveStatus.OPTIMAL, u, 0.001)


def test_between_cycles_the_floor_closes_an_open_pulse_above_the_band(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An MPC heating a room that its pulse takes above the band: while the pulse is open, a
    reading above the band hands the room to the thermostat, whose closed valve goes out
    within that minute; after the pulse has ended a reading above the band changes nothing
    (the valve is closed already), and neither does one inside the band."""
    from models.control.decision import DecisionKind

    real_decide = decide
    monkeypatch.setattr(controller_module, "decide", lambda s, m, st, th: real_decide(
        s, m, st, th, _half_heat))
    t = NOON_S - 40 * P
    runtime = _start(_room(tmp_path, safety_floor=True), t)
    room = runtime.rooms["r"]
    broker = MemoryPublisher()
    room.publisher = broker
    for k in range(30):  # past the warm-up, the room inside the band (22..25 C by day)
        _cycle(runtime, t + k * P, room_c=23.0)
    t0 = t + 29 * P
    assert room.kind is DecisionKind.MPC and broker.commands[-1]["duty"] == 0.5
    sent = len(broker.commands)

    def reading(minute: int, room_c: float, t_start: int) -> None:
        now = t_start + 60 * minute
        values = {"room_temperature": room_c, "neighbor_temperature": 22.0,
                  "ambient_temperature": 0.0, "solar_irradiance": 0.0}
        for name in REQUIRED_SENSORS:
            assert room.inputs.accept_sensor(name, values[name], now - 5, now) is None
        room.run_minute(now, now)

    reading(1, 24.9, t0)  # inside the band: the MPC's pulse stands
    assert len(broker.commands) == sent and room.mode == "mpc"
    reading(2, 25.2, t0)  # above it with the pulse open (until minute 10): closed
    closing = broker.commands[-1]
    assert (closing["mode"], closing["duty"], closing["period_s"]) == ("thermostat", 0.0, 60)
    assert room.kind is DecisionKind.FLOOR
    assert room.reason.startswith("floor: 25.20 C above 25.0 C in heating with the valve open")
    assert runtime.metrics.floors.labels("r")._value.get() == 1
    reading(3, 25.3, t0)  # the thermostat keeps it closed
    assert broker.commands[-1]["duty"] == 0.0 and room.mode == "thermostat"

    d = _cycle(runtime, t0 + P, room_c=24.0)  # back inside the band: the MPC's pulse again
    assert d.kind is DecisionKind.MPC and d.duty == 0.5 and room.mode == "mpc"
    sent = len(broker.commands)
    reading(11, 25.4, t0 + P)  # above the band after the pulse has ended: nothing to close
    assert len(broker.commands) == sent and room.kind is DecisionKind.MPC
    assert runtime.metrics.floors.labels("r")._value.get() == 1
    runtime.store.close()


def test_a_failing_mpc_goes_to_the_thermostat_until_its_charge_has_left_the_window(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_decide = decide
    monkeypatch.setattr(controller_module, "decide", lambda s, m, st, th: real_decide(
        s, m, st, th, _no_heat))
    settings = _room(tmp_path)
    t = NOON_S - 40 * P
    runtime = _start(settings, t)
    decisions: list[Decision] = []
    while not decisions or not decisions[-1].reason.startswith("comfort watchdog"):
        decisions.append(_cycle(runtime, t))
        t += P
        assert len(decisions) < 60, [d.reason for d in decisions]
    mpc = [d for d in decisions if d.mode == "mpc"]
    # 1 K below the band with the valve shut: 1/3 K h a cycle, so the 7th cycle after the
    # first MPC cycle finds 6 of them charged (2.0 K h) and the thermostat opens the valve
    assert len(mpc) == 6 and all(d.duty == 0.0 for d in mpc)
    tripped = decisions[-1]
    assert tripped.mode == "thermostat" and tripped.duty == 1.0
    assert "2.0 K h" in tripped.reason
    tripped_s = t - P
    metrics = runtime.rooms["r"].metrics
    assert metrics.fallbacks.labels("r", "comfort_watchdog")._value.get() == 1
    runtime.store.close()

    # a restart keeps the charge: it is summed from the recorded decisions and readings
    runtime = _start(settings, t)
    assert _cycle(runtime, t).reason.startswith("comfort watchdog")
    t += P
    # the thermostat keeps the room until no charged cycle is left in the window, also once
    # the charge is under the budget: the last one (judged at the trip) leaves it 24 h later;
    # a restart while the charge is under the budget keeps holding (the recorded reasons)
    released_s = tripped_s + 24 * 3600
    reasons = []
    while t < released_s:
        if reasons and reasons[-1].endswith("(1.00 K h left)"):
            runtime.store.close()
            runtime = _start(settings, t)
        d = _cycle(runtime, t)
        assert d.mode == "thermostat" and d.reason.startswith("comfort watchdog"), (t, d.reason)
        reasons.append(d.reason)
        t += P
    assert sum(r.endswith("(1.00 K h left)") for r in reasons) == 1
    assert reasons[-1].endswith("(0.33 K h left)")
    back = _cycle(runtime, t)
    assert back.mode == "mpc", back.reason
    runtime.store.close()


def test_without_the_watchdog_the_same_mpc_keeps_the_room(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_decide = decide
    monkeypatch.setattr(controller_module, "decide", lambda s, m, st, th: real_decide(
        s, m, st, th, _no_heat))
    settings = _room(tmp_path, budget_kh=0.0)
    assert settings.rooms[0].comfort_watchdog(settings.timezone) is None
    t = NOON_S - 40 * P
    runtime = _start(settings, t)
    decisions = [_cycle(runtime, t + k * P) for k in range(60)]
    assert not any(d.reason.startswith("comfort watchdog") for d in decisions)
    assert sum(d.mode == "mpc" for d in decisions) > 20
    runtime.store.close()


def test_the_decision_step_checks_the_watchdog_before_it_solves() -> None:
    """The verdict comes from the snapshot alone; no solve is started for a room over budget."""
    from test_decision import _grid, _history_and_forecast

    from mpc_cases import horizon

    hz = horizon("picnn", np.random.default_rng(3))
    history, forecast = _history_and_forecast(_grid(120, np.random.default_rng(1)), 40,
                                              hz.forecast_periods)
    cold = ComfortBand(lower_c=float(history.room_temperature_c[-8:].max()) + 1.0,
                       upper_day_c=40.0, upper_night_c=40.0)
    t0 = history.end_s
    cycles = tuple(MpcCycle(t0 - k * P, 0.0, "heating") for k in range(1, 8))
    settings = DecisionSettings(cold, watchdog=ComfortWatchdog(cold, budget_kh=2.0))

    def must_not_solve(problem: MPCProblem, solver: str) -> MPCSolution:
        raise AssertionError("solved although the watchdog tripped")

    from models.control.decision import Snapshot

    snap = Snapshot(t0, history, float(history.room_temperature_c[-1]), forecast, "heating",
                    mpc_cycles=cycles)
    d = decide(snap, RoomModel(hz), settings, Thermostat(cold), must_not_solve)
    assert d.mode == "thermostat" and d.reason.startswith("comfort watchdog") and d.duty == 1.0
    # with fewer charged cycles the MPC decides
    few = Snapshot(t0, history, float(history.room_temperature_c[-1]), forecast, "heating",
                   mpc_cycles=cycles[:2])
    assert decide(few, RoomModel(hz), settings, Thermostat(cold), _no_heat).mode == "mpc"


def test_for_the_memory_after_the_panels_fell_short_the_floor_keeps_the_thermostats_duty(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A room whose panels lost ground at full duty below the band (the floor's 1.0): back
    inside the band, short of the thermostat's opening threshold, the MPC's shut valve gives
    way to the thermostat's 1.0, also after restarts (the applied duties are the recorded
    decisions', also those older than the watchdog's day), until the shortfall memory has
    passed since the last such period; then the MPC's duty stands."""
    from models.control.decision import DecisionKind
    from models.control.shortfall import DEFAULT_MEMORY_S

    assert DEFAULT_MEMORY_S > 24 * 3600
    real_decide = decide
    monkeypatch.setattr(controller_module, "decide", lambda s, m, st, th: real_decide(
        s, m, st, th, _no_heat))
    settings = _room(tmp_path, budget_kh=0.0, safety_floor=True)
    t = NOON_S - 40 * P
    runtime = _start(settings, t)
    cold = [_cycle(runtime, t + k * P, 21.0 - 0.02 * k) for k in range(40)]
    assert [d.kind for d in cold[-5:]] == [DecisionKind.FLOOR] * 5
    t += 40 * P
    back = _cycle(runtime, t, 22.3)
    assert (back.kind, back.duty) == (DecisionKind.FLOOR, 1.0) and "fell short" in back.reason
    runtime.store.close()
    runtime = _start(settings, t + P)
    again = _cycle(runtime, t + P, 22.3)
    assert (again.kind, again.duty) == (DecisionKind.FLOOR, 1.0), again.reason
    last_short_end_s = t - P  # the last cold period that lost ground: [t - 2 P, t - P]
    t += 2 * P
    kinds = []
    restarted_late = False
    while t <= last_short_end_s + DEFAULT_MEMORY_S + P:
        if not restarted_late and t - last_short_end_s > 30 * 3600:
            runtime.store.close()
            runtime = _start(settings, t)
            restarted_late = True
        d = _cycle(runtime, t, 22.3)
        kinds.append((t - last_short_end_s < DEFAULT_MEMORY_S, d.kind, d.duty))
        t += P
    assert restarted_late
    assert [k for k in kinds if k[0] and k != (True, DecisionKind.FLOOR, 1.0)] == []
    assert [k[1:] for k in kinds if not k[0]] == [(DecisionKind.MPC, 0.0)] * 2
    runtime.store.close()
