"""Inputs of a room: rejection reasons, ages, and the grid row of an interval."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from models.timebase import BASE_PERIOD_S
from service.inputs import ACCEPTANCE_REASONS, RoomInputs
from service.topics import parse_forecast

T0 = 1_625_140_800  # 2021-07-01T12:00:00Z, on the grid


def _inputs() -> RoomInputs:
    ages = dict.fromkeys(("room_temperature", "neighbor_temperature", "ambient_temperature",
                          "solar_irradiance", "heat_energy"), 120.0)
    return RoomInputs(ages, forecast_max_age_s=2400.0, future_tolerance_s=60.0)


def test_implausible_timestamps_are_rejected_with_a_reason() -> None:
    inputs = _inputs()
    now = T0 + 30.0
    assert inputs.accept_sensor("room_temperature", 24.0, T0, now) is None
    assert inputs.accept_sensor("room_temperature", 24.1, T0, now) == "duplicate"
    assert inputs.accept_sensor("room_temperature", 24.1, T0 - 60, now) == "out_of_order"
    assert inputs.accept_sensor("room_temperature", 24.1, T0 - 600, now) == "stale"
    assert inputs.accept_sensor("room_temperature", 24.1, T0 + 600, now) == "future"
    assert inputs.accept_sensor("room_temperature", math.nan, T0 + 10, now) == "not_finite"
    assert inputs.latest("room_temperature").value == 24.0  # type: ignore[union-attr]
    assert {"duplicate", "out_of_order", "stale", "future", "not_finite"} < set(
        ACCEPTANCE_REASONS)


def test_ages_and_problems_name_each_signal() -> None:
    inputs = _inputs()
    inputs.accept_sensor("room_temperature", 24.0, T0, T0)
    for name in ("neighbor_temperature", "ambient_temperature", "solar_irradiance"):
        inputs.accept_sensor(name, 1.0, T0, T0)
    assert inputs.problems(T0 + 100) == []
    problems = inputs.problems(T0 + 300)
    assert problems[0] == "room_temperature 5.0 min old (max 2.0 min)"
    assert math.isnan(inputs.fresh_value("room_temperature", T0 + 300))
    assert _inputs().problems(T0)[0] == "room_temperature missing"


def test_the_grid_row_follows_the_measurement_table() -> None:
    inputs = _inputs()
    for k in range(1, 21):  # one reading a minute over the interval ending at T0
        t = T0 - BASE_PERIOD_S + 60 * k
        inputs.accept_sensor("room_temperature", 24.0 + 0.01 * k, t, t)
        inputs.accept_sensor("solar_irradiance", 10.0 * k, t, t)
        inputs.accept_sensor("heat_energy", -0.001, t, t)
    late = T0 + 60  # belongs to the next interval
    inputs.accept_sensor("room_temperature", 99.0, late, late)
    row = inputs.grid_row(T0)
    assert row.time_s == T0
    assert row.room_temperature == 24.2
    assert row.solar_irradiance == np.mean(10.0 * np.arange(1, 21))
    assert row.heat_energy == pytest.approx(-0.02, abs=1e-15)
    assert math.isnan(row.neighbor_temperature)


def test_forecasts_must_be_regular_and_current() -> None:
    inputs = _inputs()
    def payload(times: list[int]) -> bytes:
        from models.timebase import format_utc

        n = len(times)
        return json.dumps({"ts": [format_utc(t) for t in times],
                           "ambient_temperature": [20.0] * n,
                           "solar_irradiance": [0.0] * n}).encode()
    good = [T0 + 1200 * k for k in range(1, 30)]
    assert inputs.accept_forecast(parse_forecast(payload(good)), T0) is None
    assert inputs.forecast(T0) is not None and inputs.forecast(T0 + 3000) is None
    irregular = [*good[:3], good[3] + 60, *good[4:]]
    assert inputs.accept_forecast(parse_forecast(payload(irregular)), T0) == "irregular"
    assert inputs.accept_forecast(parse_forecast(payload(good)), T0 + 10**6) == "stale"


def test_only_the_readings_a_grid_row_can_use_are_kept() -> None:
    inputs = _inputs()
    for k in range(24 * 60):  # a day of readings, one a minute
        t = T0 + 60 * k
        assert inputs.accept_sensor("solar_irradiance", float(k % 100), t, t) is None
    kept = inputs._recent["solar_irradiance"]
    assert len(kept) == 2 * BASE_PERIOD_S // 60 + 1  # two periods, not the last 256
    end = T0 + 60 * (24 * 60 - 1)
    grid_t = end - end % BASE_PERIOD_S
    expected = np.mean([float(k % 100) for k in range(24 * 60)
                        if grid_t - BASE_PERIOD_S < T0 + 60 * k <= grid_t])
    assert inputs.grid_row(grid_t).solar_irradiance == pytest.approx(expected)


def test_a_stale_reading_of_a_slow_gateway_says_which_setting_to_change() -> None:
    """A gateway that publishes every 5 minutes against the default maximum age of 2 minutes:
    the problem names the cadence and the setting; a fast sensor that merely stopped does not
    get the hint."""
    inputs = _inputs()
    t0 = 1_625_140_800.0
    for k in range(4):
        assert inputs.accept_sensor("room_temperature", 23.0, t0 + 300 * k, t0 + 300 * k) is None
        assert inputs.accept_sensor("ambient_temperature", 20.0, t0 + 60 * k, t0 + 60 * k) is None
    now = t0 + 900 + 200
    problems = inputs.problems(now)
    slow = next(p for p in problems if p.startswith("room_temperature"))
    assert slow.endswith("its readings come every 5.0 min: set the room's sensor_interval_s = "
                         "300 (or max_age_s.room_temperature)")
    stopped = next(p for p in problems if p.startswith("ambient_temperature"))
    assert "sensor_interval_s" not in stopped


def _learning() -> RoomInputs:
    return RoomInputs(dict.fromkeys(("room_temperature", "neighbor_temperature",
                                     "ambient_temperature", "solar_irradiance", "heat_energy")),
                      forecast_max_age_s=2400.0, future_tolerance_s=60.0)


def test_a_learned_maximum_age_follows_a_five_minute_gateway() -> None:
    """With no interval configured, a sensor read every 5 minutes is stale after 10: the cycle
    at :00 uses the reading of :55 (with 2 minutes it would have fallen back), and the row holds
    it; before two readings the contract's minute applies."""
    inputs = _learning()
    assert inputs.max_age("room_temperature") == 120.0 and inputs.learned("room_temperature")
    for k in range(6):
        ts = T0 - 1800 + 300 * k
        assert inputs.accept_sensor("room_temperature", 23.0 + 0.1 * k, ts, ts + 2) is None
    assert inputs.interval_s("room_temperature") == 300.0
    assert inputs.max_age("room_temperature") == 600.0
    assert inputs.problems(T0 + 240, ("room_temperature",)) == []
    assert inputs.grid_row(T0).room_temperature == pytest.approx(23.5)
    stale = inputs.problems(T0 - 300 + 601, ("room_temperature",))
    assert stale == ["room_temperature 10.0 min old (max 10.0 min)"]


def test_a_learned_interval_is_capped_at_half_a_period_and_the_problem_names_the_setting() -> None:
    """Readings every 15 minutes are not trusted for 30: the learned interval stops at 10
    minutes, and the stale reading's problem names max_age_s, the setting that would accept it."""
    inputs = _learning()
    for k in range(4):
        ts = T0 + 900 * k
        assert inputs.accept_sensor("ambient_temperature", 20.0, ts, ts) is None
    assert inputs.max_age("ambient_temperature") == 2 * BASE_PERIOD_S / 2
    now = T0 + 2700 + 1300
    (problem,) = inputs.problems(now, ("ambient_temperature",))
    assert problem.endswith("its readings come every 15.0 min: set "
                            "max_age_s.ambient_temperature = 1800")
    # a reading older than the learned age on arrival is refused as stale
    assert inputs.accept_sensor("ambient_temperature", 20.0, now - 1300, now) == "stale"
