"""Synthetic weather: solar geometry, reproducibility and a plausible Dübendorf year."""

from __future__ import annotations

import numpy as np
import pytest

from models.timebase import parse_utc
from models.weather.synthetic import clear_sky_ghi, solar_cos_zenith, synthetic_weather


def test_solar_geometry_at_duebendorf() -> None:
    day = parse_utc("2021-06-21") + 60 * np.arange(1440)
    cosz = solar_cos_zenith(day)
    noon = int(np.argmax(cosz))
    assert 11 * 60 + 15 <= noon <= 11 * 60 + 35  # solar noon, UTC, at 8.61 E
    elevation = np.degrees(np.arcsin(cosz.max()))
    assert elevation == pytest.approx(90.0 - 47.40 + 23.44, abs=0.3)
    assert clear_sky_ghi(day).max() == pytest.approx(930.0, abs=40.0)
    assert clear_sky_ghi(np.array([parse_utc("2021-06-21T22:00:00Z")]))[0] == 0.0


def test_synthetic_weather_is_reproducible_and_consistent_across_windows() -> None:
    start = parse_utc("2021-01-01")
    a = synthetic_weather(start, 30, seed=7)
    b = synthetic_weather(start, 30, seed=7)
    c = synthetic_weather(start, 30, seed=8)
    assert np.array_equal(a.ambient_temperature_c, b.ambient_temperature_c)
    assert np.array_equal(a.solar_irradiance_w_m2, b.solar_irradiance_w_m2)
    assert not np.array_equal(a.ambient_temperature_c, c.ambient_temperature_c)
    part = synthetic_weather(start + 86400 * 10, 2, seed=7)
    assert np.allclose(part.ambient_temperature_c, a.ambient_temperature_c[14400 : 14400 + 2880])
    assert np.allclose(part.solar_irradiance_w_m2, a.solar_irradiance_w_m2[14400 : 14400 + 2880])


def test_synthetic_year_is_plausible_for_duebendorf() -> None:
    w = synthetic_weather(parse_utc("2021-01-01"), 365, seed=0, step_s=600)
    temp = w.ambient_temperature_c
    monthly = [m.mean() for m in np.array_split(temp, 12)]
    assert -3.0 < monthly[0] < 4.0
    assert 15.0 < monthly[6] < 23.0
    assert -20.0 < temp.min() and temp.max() < 38.0
    annual_kwh_m2 = w.solar_irradiance_w_m2.sum() * 600 / 3.6e6
    assert 1000.0 < annual_kwh_m2 < 1400.0
    night = (w.time_s % 86400) // 3600 == 0  # 00:00-01:00 UTC
    assert np.all(w.solar_irradiance_w_m2[night] == 0.0)
