"""The pulse period chosen from the room's swing: the swing of one period, the choice, the
choice on a population of rooms against their true swing, and the pulse watch of a room of
hand-placed models."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from models.control.pulse import (
    PULSE_PERIODS_S,
    SwingReport,
    SwingSample,
    caused_swing_k,
    choose_pulse_period,
    detrended_swing_k,
    measuring_period_s,
    swing_report,
)
from models.room.plant import Room, RoomParameters, RoomState, WeatherSample
from models.room.population import draw_rooms
from models.room.valve import pwm_open_fraction
from models.timebase import BASE_PERIOD_S
from service.config import RoomSettings, Settings, StoreSettings

from mpc_cases import random_pair_files

T0 = 1_625_097_600  # 2021-07-01T00:00:00Z
TOLERANCE_K = 0.4


def test_the_swing_is_the_range_about_the_trend() -> None:
    """A 0.3 K triangle on a 1 K/h drift: 0.3 K (the drift is not a swing); too few readings
    give NaN."""
    t = np.arange(21) * 60.0
    triangle = 0.3 * (1.0 - np.abs(t - 600.0) / 600.0)
    assert detrended_swing_k(t, 22.0 + t / 3600.0 + triangle) == pytest.approx(0.3, abs=0.02)
    assert detrended_swing_k(t, 22.0 + t / 3600.0) == pytest.approx(0.0, abs=1e-9)
    assert math.isnan(detrended_swing_k(t[:10], triangle[:10]))


def test_the_least_sampled_period_is_measured_next() -> None:
    assert measuring_period_s([]) == 1200  # ties: the longest
    taken = [SwingSample(1200, 0.5, 0.3), SwingSample(600, 0.0, 0.1)]  # 600's is steady
    assert measuring_period_s(taken) == 600
    assert measuring_period_s([*taken, SwingSample(600, 0.4, 0.2)]) == 300


def test_the_choice_is_the_longest_period_within_the_tolerance() -> None:
    """The caused swing is the pulsing samples' median less the steady ones'; the longest period
    within the tolerance wins, the least swing where none is, nothing before enough samples."""
    def pulsing(swings: dict[int, float], n: int = 8) -> list[SwingSample]:
        return [SwingSample(p, 0.5, v) for p, v in swings.items() for _ in range(n)]

    # spreads add in quadrature: 0.5 K of pulsing samples over 0.3 K of noise is 0.4 K
    steady = [SwingSample(1200, 0.0, 0.3)] * 8
    assert caused_swing_k(steady + pulsing({600: 0.5}), 600) == (pytest.approx(0.40), 8)
    choice = choose_pulse_period(steady + pulsing({1200: 0.9, 600: 0.5, 300: 0.35}),
                                 PULSE_PERIODS_S, TOLERANCE_K, 8)
    assert choice is not None and choice.period_s == 600  # 0.40 K caused: within
    assert choice.swing_k[1200] == pytest.approx(math.sqrt(0.81 - 0.09))
    assert choice.samples[300] == 8
    assert "600 s" in choice.reason and "0.85 K" in choice.reason
    slow = choose_pulse_period(steady + pulsing({1200: 0.2, 600: 0.1, 300: 0.1}),
                               PULSE_PERIODS_S, TOLERANCE_K, 8)
    assert slow is not None and slow.period_s == 1200
    fast = choose_pulse_period(steady + pulsing({1200: 2.0, 600: 1.5, 300: 0.9}),
                               PULSE_PERIODS_S, TOLERANCE_K, 8)
    assert fast is not None and fast.period_s == 300 and "no period" in fast.reason
    assert choose_pulse_period(steady + pulsing({1200: 0.2, 600: 0.1, 300: 0.1}, 7),
                               PULSE_PERIODS_S, TOLERANCE_K, 8) is None
    assert choose_pulse_period(pulsing({1200: 0.2, 600: 0.1, 300: 0.1}),
                               PULSE_PERIODS_S, TOLERANCE_K, 8) is None  # no steady sample


def _weather(t: int) -> WeatherSample:
    hour = (t % 86400) / 3600.0
    return WeatherSample(24.0 + 4.0 * math.sin((hour - 9.0) * math.pi / 12.0),
                         max(0.0, 600.0 * math.sin((hour - 6.0) * math.pi / 12.0)))


def _two_days(params: RoomParameters, seed: int | None,
              period_of: Callable[[list[SwingSample]], int]) -> list[SwingSample]:
    """Two days of the room under a daily ambient swing and sun, a swing sample each control
    period: with ``seed``, an excitation-like valve (a random level each period) read with
    0.05 K noise; without, duty 0.5 read exactly."""
    rng = np.random.default_rng(seed)
    room = Room(params, initial=RoomState.uniform(24.0))
    samples = []
    times, temps = [float(T0)], [24.0]
    for k in range(2 * 72):
        t0 = T0 + k * BASE_PERIOD_S
        period_s = period_of(samples)
        duty = 0.5 if seed is None else float(rng.choice([0.0, 1.0 / 3.0, 0.5, 2.0 / 3.0, 1.0]))
        times, temps = times[-1:], temps[-1:]  # the reading at t0 opens the period
        for minute in range(20):
            t = t0 + 60 * minute
            m = room.step(pwm_open_fraction(duty, period_s, t, t + 60), _weather(t), t)
            times.append(float(m.time_s))
            temps.append(m.room_temperature_c + (0.0 if seed is None else 0.05 * rng.normal()))
        samples.append(SwingSample(period_s, duty, detrended_swing_k(times, temps)))
    return samples


def _true_swing_k(params: RoomParameters, period_s: int) -> float:
    """The median swing of two noise-free days at duty 0.5 and ``period_s``, K."""
    return float(np.median([s.swing_k for s in _two_days(params, None, lambda _: period_s)]))


def test_the_choice_on_a_population_matches_the_rooms_true_swing() -> None:
    """Fourteen rooms (UMAR's and a fresh population draw, air nodes of 0.06 to 1 MJ/K): the
    period chosen from two noisy days of excitation is the one the true swing gives, up to a
    quarter of the tolerance either side (a room that close may go either way)."""
    rooms = [RoomParameters(), *(r.params for r in draw_rooms(13, seed=29))]
    chosen_periods = []
    for k, params in enumerate(rooms):
        choice = choose_pulse_period(_two_days(params, 100 + k, measuring_period_s),
                                     PULSE_PERIODS_S, TOLERANCE_K, 8)
        truth = {p: _true_swing_k(params, p) for p in PULSE_PERIODS_S}
        chosen = None if choice is None else choice.period_s
        assert chosen is not None, k
        chosen_periods.append(chosen)
        longer = [p for p in PULSE_PERIODS_S if p > chosen]
        # never a needlessly short pulse: each longer period truly swings beyond the tolerance
        assert all(truth[p] > 0.75 * TOLERANCE_K for p in longer), (k, truth, chosen)
        # never a swing beyond the tolerance where a shorter period would have kept it
        if chosen != min(PULSE_PERIODS_S):
            assert truth[chosen] <= 1.25 * TOLERANCE_K, (k, truth, chosen)
    assert chosen_periods[0] == 1200  # UMAR's room in July keeps the pulse its models learned
    assert len(set(chosen_periods)) == 3, chosen_periods  # the population needs all three


# -- the pulse watch of hand-placed models --------------------------------------------------------
def _watched_room(tmp_path: Path, params: RoomParameters, monkeypatch: pytest.MonkeyPatch,
                  days: float, start_s: int = T0) -> tuple[Settings, list[SwingReport]]:
    """A room of hand-placed models whose MPC (a stand-in) commands a random level each cycle
    at the default 1200 s pulses, on the simulated room ``params``, its readings every minute
    with 0.05 K of noise; the watch's report after each cycle."""
    from models.control.decision import Decision, DecisionKind
    from service import controller as controller_module
    from service.clock import SimClock
    from service.runtime import Runtime

    rng = np.random.default_rng(3)
    monkeypatch.setattr(controller_module, "decide", lambda s, m, st, th: Decision(
        DecisionKind.MPC, float(rng.choice([0.0, 1.0 / 3.0, 0.5, 2.0 / 3.0, 1.0])),
        "mpc: stand-in"))
    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"), rooms=[
        RoomSettings(name="r", models=random_pair_files(tmp_path), supply_mode="cooling")])
    runtime = Runtime.create(settings, SimClock(start_s, 1.0, 0.0, wall_time=lambda: 0.0),
                             connect=False)
    controller = runtime.rooms["r"]
    controller.restore(start_s)
    plant = Room(params, initial=RoomState.uniform(24.0))
    reports = []
    duty, t = 0.0, start_s
    while t < start_s + days * 86400:
        w = _weather(t)
        values = {"room_temperature": plant.state.air_c + 0.05 * rng.normal(),
                  "neighbor_temperature": 24.0, "ambient_temperature": w.ambient_temperature_c,
                  "solar_irradiance": w.solar_irradiance_w_m2}
        for name, value in values.items():
            controller.inputs.accept_sensor(name, value, t, t)
        if t % BASE_PERIOD_S == 0:
            decision = controller.run_cycle(t, t + 0.5)
            assert decision is not None
            duty = decision.duty
            reports.append(controller.pulse_watch.report())
        else:
            controller.run_minute(t, t + 0.5)
        plant.step(pwm_open_fraction(duty, 1200, t, t + 60), w, t)
        t += 60
    runtime.store.close()
    return settings, reports


def test_a_room_of_hand_placed_models_reports_how_much_its_pulses_swing_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two days: UMAR's room at 1200 s is within the tolerance, a light population room (2 K
    at 1200 s and duty 0.5) is not, and its report says which shorter periods to try; the
    report is in /status and the metrics, and a restart goes on from the stored samples."""
    light = draw_rooms(13, seed=29)[1].params
    for params, within in ((RoomParameters(), True), (light, False)):
        folder = tmp_path / str(within)
        folder.mkdir()
        settings, reports = _watched_room(folder, params, monkeypatch, 2.0)
        assert reports[0].within is None and "being measured" in reports[0].text()
        last = reports[-1]
        assert last.period_s == 1200 and last.within is within, last
        assert last.pulsing_samples >= 6 and last.steady_samples >= 6
        if within:
            assert last.swing_k < 0.4 and "within 0.4 K" in last.text()
        else:
            assert last.swing_k > 0.8
            assert "more than 0.4 K: a shorter pwm_period_s (600 s or 300 s)" in last.text()
    # the status and the metrics of the light room; a restart keeps its samples
    from service.clock import SimClock
    from service.runtime import Runtime

    runtime = Runtime.create(settings, SimClock(T0 + 3 * 86400, 1.0, 0.0,
                                                wall_time=lambda: 0.0), connect=False)
    room = runtime.rooms["r"]
    room.restore(T0 + 3 * 86400)
    status = room.status(T0 + 3 * 86400, None)
    assert status.lifecycle is None and status.pulse_swing is not None
    assert status.pulse_swing.within is False
    assert status.pulse_swing.swing_k == pytest.approx(last.swing_k, abs=1e-3)
    assert status.pulse_swing.pulsing_samples == last.pulsing_samples
    assert runtime.metrics.registry.get_sample_value(
        "icnn_mpc_pulse_swing_kelvin", {"room": "r"}) == pytest.approx(last.swing_k, abs=1e-3)
    runtime.store.close()


def test_the_swing_report_waits_for_its_samples() -> None:
    steady = [SwingSample(1200, 0.0, 0.05)] * 5
    pulsing = [SwingSample(1200, 0.5, 0.5)] * 6
    assert swing_report(steady + pulsing, 1200, 0.4, 6).within is None
    report = swing_report([*steady, SwingSample(1200, 1.0, 0.05), *pulsing], 1200, 0.4, 6)
    assert report.within is False and report.swing_k == pytest.approx(math.sqrt(0.25 - 0.0025))
    # samples of another period are not this one's
    assert swing_report([*steady, *steady, *[SwingSample(600, 0.5, 0.1)] * 6], 1200, 0.4,
                        6).within is None
    assert "no shorter period" in swing_report(
        [*steady, *steady, *[SwingSample(300, 0.5, 0.9)] * 6], 300, 0.4, 6).text()
