"""Weather series: resampling and mapping a file to a period."""

from __future__ import annotations

import numpy as np
import pytest

from models.errors import ConfigError, DataError
from models.timebase import format_utc, parse_utc
from models.weather.files import read_weather
from models.weather.series import WeatherSeries, resample, weather_for_period

from reference_weather import BASEL, PAYERNE, reference_file


def test_resampling_hourly_to_minutes_preserves_interval_means() -> None:
    t = parse_utc("2021-06-01") + 3600 * np.arange(48)
    ghi = np.maximum(0.0, 800.0 * np.sin(np.pi * ((np.arange(48) % 24) - 5) / 15))
    ghi[30] = 0.0  # a lone dark hour inside the day
    temp = 15.0 + 5.0 * np.sin(np.arange(48) / 4)
    w = WeatherSeries(t, temp, ghi, 3600)
    fine = resample(w, 60)
    assert fine.step_s == 60
    assert len(fine) == 48 * 60
    means = fine.solar_irradiance_w_m2.reshape(48, 60).mean(axis=1)
    assert np.allclose(means, ghi, rtol=1e-12, atol=1e-9)
    assert fine.solar_irradiance_w_m2.min() >= 0.0
    assert np.all(fine.solar_irradiance_w_m2[30 * 60 : 31 * 60] == 0.0)
    # temperature: linear between interval midpoints
    # minute 120 is 02:00-02:01, its midpoint 30.5 minutes past the 01:30 midpoint of hour 1
    expected = temp[1] + (30.5 / 60.0) * (temp[2] - temp[1])
    assert fine.ambient_temperature_c[120] == pytest.approx(expected, rel=1e-12)
    coarse = resample(fine, 1200)
    assert np.allclose(coarse.solar_irradiance_w_m2.reshape(48, 3).mean(axis=1), ghi)
    with pytest.raises(ConfigError, match="one must divide the other"):
        resample(w, 7 * 60)


def test_typical_year_repeats_and_short_files_shift_by_years() -> None:
    basel = read_weather(reference_file(BASEL))
    year = weather_for_period(basel, parse_utc("2021-01-01"), parse_utc("2022-01-01"))
    assert len(year) == 8760
    assert format_utc(year.start_s) == "2021-01-01T00:00:00Z"
    # the last hour of 2021 is the first of the file (local midnight of 1 January)
    assert year.ambient_temperature_c[-1] == basel.ambient_temperature_c[0]
    later = weather_for_period(basel, parse_utc("2023-07-01"), parse_utc("2023-07-02"))
    assert np.array_equal(
        later.ambient_temperature_c,
        weather_for_period(basel, parse_utc("2021-07-01"), parse_utc("2021-07-02"))
        .ambient_temperature_c,
    )
    payerne = read_weather(reference_file(PAYERNE))
    june = weather_for_period(payerne, parse_utc("2021-06-10"), parse_utc("2021-06-15"))
    assert np.array_equal(june.ambient_temperature_c,
                          payerne.window(parse_utc("2016-06-10"), parse_utc("2016-06-15"))
                          .ambient_temperature_c)
    with pytest.raises(DataError, match="not a full typical year"):
        weather_for_period(payerne, parse_utc("2021-01-01"), parse_utc("2021-01-05"))
