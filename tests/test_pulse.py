"""The pulse period chosen from the room's swing: the swing of one period, the choice, and the
choice on a population of rooms against their true swing."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from models.control.pulse import (
    PULSE_PERIODS_S,
    SwingSample,
    caused_swing_k,
    choose_pulse_period,
    detrended_swing_k,
    measuring_period_s,
)
from models.room.plant import Room, RoomParameters, RoomState, WeatherSample
from models.room.population import draw_rooms
from models.room.valve import pwm_open_fraction
from models.timebase import BASE_PERIOD_S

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
