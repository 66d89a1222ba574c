"""Weather: readers on real and hand-made files, resampling, synthetic weather, forecasts."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from models.errors import ConfigError, DataError
from models.weather import (
    ForecastError,
    WeatherSeries,
    clear_sky_ghi,
    format_utc,
    parse_utc,
    perfect_forecast,
    persistence_forecast,
    read_epw,
    read_weather,
    read_weather_csv,
    resample,
    solar_cos_zenith,
    synthetic_weather,
    weather_for_period,
)

WEATHER_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "weather"
PAYERNE = WEATHER_DIR / "payerne_bsrn_2016-06_1min.csv"
BASEL = WEATHER_DIR / "basel_typical_year_1h.csv"


def _need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"reference weather file {path} is not available")
    return path


def _write_csv(path: Path, rows: list[tuple[str, str, str]]) -> Path:
    lines = ["timestamp_utc,ambient_temperature_c,ghi_w_m2,dni_w_m2"]
    lines += [f"{t},{temp},{ghi},0" for t, temp, ghi in rows]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _minutes(start: str, n: int) -> list[str]:
    t0 = parse_utc(start)
    return [format_utc(t0 + 60 * i) for i in range(n)]


# -- real files --------------------------------------------------------------------------------


def test_payerne_reader_fills_gaps_and_clips_night_noise() -> None:
    w = read_weather(_need(PAYERNE))
    assert w.step_s == 60
    assert len(w) == 43200
    assert format_utc(w.start_s) == "2016-06-01T00:00:00Z"
    assert format_utc(w.end_s) == "2016-07-01T00:00:00Z"
    assert np.all(np.isfinite(w.ambient_temperature_c))
    assert np.all(np.isfinite(w.solar_irradiance_w_m2))
    assert w.solar_irradiance_w_m2.min() == 0.0  # the -1 W/m2 at night are clipped
    assert w.solar_irradiance_w_m2.max() == pytest.approx(1404.0)
    assert w.ambient_temperature_c.min() == pytest.approx(8.0)
    assert w.ambient_temperature_c.max() == pytest.approx(31.7)
    # the first minute has no irradiance in the file: held from its neighbour (night, 0)
    assert w.solar_irradiance_w_m2[0] == 0.0


def test_basel_typical_year_is_hourly_without_gaps() -> None:
    w = read_weather(_need(BASEL))
    assert w.step_s == 3600
    assert len(w) == 8760
    assert format_utc(w.start_s) == "2020-12-31T23:00:00Z"
    assert w.end_s - w.start_s == 365 * 86400
    # annual global irradiation of the Swiss plateau
    assert 1000.0 < w.solar_irradiance_w_m2.sum() / 1000.0 < 1400.0


# -- CSV gaps and bad input --------------------------------------------------------------------


def test_short_gap_is_interpolated_linearly(tmp_path: Path) -> None:
    times = _minutes("2021-06-01T00:00:00Z", 120)
    rows = [(t, f"{10.0 + i * 0.1:.1f}", "100") for i, t in enumerate(times)]
    for i in range(40, 70):  # a 30-minute gap in both columns
        rows[i] = (times[i], "", "")
    w = read_weather_csv(_write_csv(tmp_path / "w.csv", rows))
    assert np.allclose(w.ambient_temperature_c, 10.0 + 0.1 * np.arange(120))
    assert np.allclose(w.solar_irradiance_w_m2, 100.0)


def test_missing_rows_are_gaps_too(tmp_path: Path) -> None:
    times = _minutes("2021-06-01T00:00:00Z", 60)
    rows = [(t, f"{i:.1f}", "5") for i, t in enumerate(times) if not 10 <= i < 20]
    w = read_weather_csv(_write_csv(tmp_path / "w.csv", rows))
    assert len(w) == 60
    assert np.allclose(w.ambient_temperature_c, np.arange(60.0))


def test_long_gap_is_filled_from_the_previous_day_and_reported(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    times = [format_utc(parse_utc("2021-06-01") + 600 * i) for i in range(2 * 144)]
    rows = [(t, f"{(i % 144) * 0.1:.1f}", "0") for i, t in enumerate(times)]
    for i in range(144 + 30, 144 + 48):  # 3 hours missing on day 2
        rows[i] = (times[i], "", "0")
    with caplog.at_level(logging.WARNING, logger="models.weather"):
        w = read_weather_csv(_write_csv(tmp_path / "w.csv", rows))
    assert np.allclose(w.ambient_temperature_c[144:], w.ambient_temperature_c[:144])
    assert "1 gaps longer than" in caplog.text
    assert "(18 values)" in caplog.text


def test_gap_longer_than_the_maximum_raises_naming_the_column(tmp_path: Path) -> None:
    times = _minutes("2021-06-01T00:00:00Z", 600)
    rows = [(t, "12.0", "" if 100 <= i < 500 else "3") for i, t in enumerate(times)]
    path = _write_csv(tmp_path / "w.csv", rows)
    with pytest.raises(DataError, match=r"'ghi_w_m2'.*gap of 6\.7 h from 2021-06-01T01:40:00Z"):
        read_weather_csv(path, max_gap_s=3 * 3600)


@pytest.mark.parametrize(
    ("row", "message"),
    [
        (("2021-06-01T00:02:00Z", "warm", "1"), "line 4, column 'ambient_temperature_c'"),
        (("2021-06-01T00:02:00Z", "12", "-300"), "line 4, column 'ghi_w_m2'"),
        (("2021-06-01T00:02:00Z", "99", "1"), "line 4, column 'ambient_temperature_c'"),
        (("yesterday", "12", "1"), "line 4, column 'timestamp_utc'"),
        (("2021-06-01T00:00:30Z", "12", "1"), "line 4: timestamp not after"),
    ],
)
def test_bad_csv_values_name_column_and_line(
    tmp_path: Path, row: tuple[str, str, str], message: str
) -> None:
    rows = [("2021-06-01T00:00:00Z", "12", "1"), ("2021-06-01T00:01:00Z", "12", "1"), row]
    with pytest.raises(DataError, match=message):
        read_weather_csv(_write_csv(tmp_path / "w.csv", rows))


def test_missing_column_is_named(tmp_path: Path) -> None:
    path = tmp_path / "w.csv"
    path.write_text("timestamp_utc,ambient_temperature_c\n2021-06-01T00:00:00Z,1\n")
    with pytest.raises(DataError, match="missing column 'ghi_w_m2'"):
        read_weather_csv(path)


def test_negative_irradiance_is_clipped(tmp_path: Path) -> None:
    times = _minutes("2021-06-01T00:00:00Z", 3)
    w = read_weather_csv(_write_csv(tmp_path / "w.csv", [(t, "9", "-1") for t in times]))
    assert np.all(w.solar_irradiance_w_m2 == 0.0)


def test_end_label_shifts_to_interval_starts(tmp_path: Path) -> None:
    rows = [(format_utc(parse_utc("2021-06-01T01:00:00Z") + 3600 * i), "5", "0") for i in range(3)]
    w = read_weather_csv(_write_csv(tmp_path / "w.csv", rows), label="end")
    assert format_utc(w.start_s) == "2021-06-01T00:00:00Z"


# -- EPW ---------------------------------------------------------------------------------------


def _write_epw(path: Path, temps: list[float], ghis: list[float], tz: str = "1.0") -> Path:
    header = [
        f"LOCATION,Testville,ZH,CHE,handmade,066600,47.40,8.61,{tz},430.0",
        "DESIGN CONDITIONS,0",
        "TYPICAL/EXTREME PERIODS,0",
        "GROUND TEMPERATURES,0",
        "HOLIDAYS/DAYLIGHT SAVINGS,No,0,0,0",
        "COMMENTS 1,written by the test",
        "COMMENTS 2,",
        "DATA PERIODS,1,1,Data,Sunday, 1/ 1,12/31",
    ]
    rows = []
    for k, (temp, ghi) in enumerate(zip(temps, ghis, strict=True)):
        day, hour = 1 + k // 24, 1 + k % 24
        fields = [
            "2019", "1", str(day), str(hour), "60", "?9?9?9?9E0?9?9?9", f"{temp:.1f}", "0.0",
            "80", "96000", "0", "0", "300", f"{ghi:.0f}", "0", "0",
        ] + ["0"] * 19
        rows.append(",".join(fields))
    path.write_text("\n".join(header + rows) + "\n", encoding="utf-8")
    return path


def test_epw_reader_converts_local_standard_time_to_utc(tmp_path: Path) -> None:
    temps = [float(k) for k in range(48)]
    ghis = [0.0] * 7 + [100.0 * k for k in range(10)] + [0.0] * 7 + [50.0] * 24
    w = read_epw(_write_epw(tmp_path / "t.epw", temps, ghis))
    assert w.step_s == 3600
    assert len(w) == 48
    # hour 1 of 1 January, UTC+1: the interval 00:00..01:00 local = 23:00..00:00 UTC
    assert format_utc(w.start_s) == "2018-12-31T23:00:00Z"
    assert np.allclose(w.solar_irradiance_w_m2, ghis)
    # interval temperature: mean of the samples at its two ends (the first one: its own)
    assert w.ambient_temperature_c[0] == pytest.approx(0.0)
    assert np.allclose(w.ambient_temperature_c[1:], np.arange(1, 48) - 0.5)


def test_epw_missing_markers_are_gaps(tmp_path: Path) -> None:
    temps = [10.0, 11.0, 99.9, 13.0] + [14.0] * 20
    ghis = [0.0, 9999.0, 0.0, 0.0] + [0.0] * 20
    w = read_epw(_write_epw(tmp_path / "t.epw", temps, ghis, tz="-5"))
    assert format_utc(w.start_s) == "2019-01-01T05:00:00Z"
    assert np.all(np.isfinite(w.ambient_temperature_c))
    assert w.solar_irradiance_w_m2[1] == 0.0


def test_bad_epw_names_the_field(tmp_path: Path) -> None:
    path = _write_epw(tmp_path / "t.epw", [1.0] * 24, [0.0] * 24)
    text = path.read_text().splitlines()
    fields = text[10].split(",")
    fields[6] = "hot"
    text[10] = ",".join(fields)
    path.write_text("\n".join(text))
    with pytest.raises(DataError, match=r"line 11, column 'dry bulb temperature \(field 7\)'"):
        read_epw(path)
    path.write_text("not an epw\n")
    with pytest.raises(DataError, match="not an EPW file"):
        read_weather(path.rename(tmp_path / "x.epw"))
    broken = _write_epw(tmp_path / "z.epw", [1.0] * 24, [0.0] * 24, tz="east")
    with pytest.raises(DataError, match="time zone"):
        read_epw(broken)


# -- resampling and periods --------------------------------------------------------------------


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
    basel = read_weather(_need(BASEL))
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
    payerne = read_weather(_need(PAYERNE))
    june = weather_for_period(payerne, parse_utc("2021-06-10"), parse_utc("2021-06-15"))
    assert np.array_equal(june.ambient_temperature_c,
                          payerne.window(parse_utc("2016-06-10"), parse_utc("2016-06-15"))
                          .ambient_temperature_c)
    with pytest.raises(DataError, match="not a full typical year"):
        weather_for_period(payerne, parse_utc("2021-01-01"), parse_utc("2021-01-05"))


# -- solar geometry and synthetic weather ------------------------------------------------------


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


# -- forecasts ---------------------------------------------------------------------------------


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
