"""Weather forecasts: the convention, seeded error, persistence."""

from __future__ import annotations

import numpy as np
import pytest

from models.errors import ConfigError, DataError
from models.timebase import parse_utc
from models.weather.forecast import ForecastError, perfect_forecast, persistence_forecast
from models.weather.synthetic import synthetic_weather


def test_perfect_forecast_gives_interval_means_at_interval_ends() -> None:
    start = parse_utc("2021-06-01")
    w = synthetic_weather(start, 3, seed=1)
    t0 = start + 86400 + 7 * 60
    f = perfect_forecast(w, t0, 24 * 3600, 1200)
    assert len(f.time_s) == 72
    assert f.time_s[0] == t0 + 1200
    assert f.origin_s == t0
    i0 = (t0 - start) // 60
    # temperature at the interval end (between two minutes), irradiance over the interval
    end = i0 + 20
    assert f.ambient_temperature_c[0] == pytest.approx(
        0.5 * (w.ambient_temperature_c[end - 1] + w.ambient_temperature_c[end]))
    assert f.solar_irradiance_w_m2[5] == pytest.approx(
        w.solar_irradiance_w_m2[i0 + 100 : i0 + 120].mean()
    )
    with pytest.raises(DataError, match="forecast needs weather"):
        perfect_forecast(w, start + 2 * 86400 + 3600, 24 * 3600)


def test_forecast_error_is_seeded_and_keeps_irradiance_non_negative() -> None:
    start = parse_utc("2021-06-01")
    w = synthetic_weather(start, 3, seed=1)
    error = ForecastError(temperature_std_k=1.5, irradiance_rel_std=0.6)
    a = perfect_forecast(w, start + 86400, 86400, error=error, seed=4)
    b = perfect_forecast(w, start + 86400, 86400, error=error, seed=4)
    c = perfect_forecast(w, start + 86400 + 1200, 86400, error=error, seed=4)
    truth = perfect_forecast(w, start + 86400, 86400)
    assert np.array_equal(a.ambient_temperature_c, b.ambient_temperature_c)
    assert not np.allclose(a.ambient_temperature_c, truth.ambient_temperature_c)
    assert not np.allclose(a.ambient_temperature_c[:-1], c.ambient_temperature_c[1:])
    assert a.solar_irradiance_w_m2.min() >= 0.0
    with pytest.raises(ConfigError, match="temperature_ar"):
        ForecastError(temperature_ar=1.0)


def test_persistence_forecast_holds_temperature_and_repeats_yesterday() -> None:
    start = parse_utc("2021-06-01")
    w = synthetic_weather(start, 3, seed=2)
    t0 = start + 2 * 86400
    history = w.window(start, t0)
    f = persistence_forecast(history, t0, 6 * 3600, 1200)
    assert np.all(f.ambient_temperature_c == w.ambient_temperature_c[(t0 - start) // 60 - 1])
    yesterday = perfect_forecast(w, t0 - 86400, 6 * 3600, 1200)
    assert np.allclose(f.solar_irradiance_w_m2, yesterday.solar_irradiance_w_m2)
    with pytest.raises(DataError, match="forecast needs weather"):
        persistence_forecast(history.window(t0 - 3600 * 5, t0), t0, 3600)
