"""Weather files: the readers on real and hand-made CSV and EPW files, gaps and bad input."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from models.errors import DataError
from models.timebase import format_utc, parse_utc
from models.weather.files import read_epw, read_weather, read_weather_csv

from reference_weather import BASEL, PAYERNE, reference_file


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
    w = read_weather(reference_file(PAYERNE))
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
    w = read_weather(reference_file(BASEL))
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


def test_short_gaps_at_the_ends_of_the_file_are_held(tmp_path: Path) -> None:
    times = _minutes("2021-06-01T00:00:00Z", 120)
    rows = [(t, f"{10.0 + i * 0.1:.1f}", "100") for i, t in enumerate(times)]
    for i in [*range(0, 5), *range(110, 120)]:
        rows[i] = (times[i], "", "")
    w = read_weather_csv(_write_csv(tmp_path / "w.csv", rows))
    assert np.all(w.ambient_temperature_c[:5] == w.ambient_temperature_c[5])
    assert np.all(w.ambient_temperature_c[110:] == w.ambient_temperature_c[109])
    assert w.ambient_temperature_c[5] == 10.5 and w.ambient_temperature_c[109] == 20.9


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
    with caplog.at_level(logging.WARNING, logger="models.weather.files"):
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


def test_binary_weather_files_are_refused_in_one_line(tmp_path: Path) -> None:
    junk = b"\xff\xfe\x00\x01" + bytes(range(256)) * 16
    for name in ("w.csv", "w.epw"):
        path = tmp_path / name
        path.write_bytes(junk)
        with pytest.raises(DataError, match=r"binary|UTF-8") as info:
            read_weather(path)
        assert "\n" not in str(info.value)


def test_weather_timestamps_without_offset_are_read_as_utc_and_logged(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rows = [(t.rstrip("Z"), "20.0", "100") for t in _minutes("2021-06-01T00:00:00Z", 5)]
    with caplog.at_level(logging.WARNING):
        series = read_weather_csv(_write_csv(tmp_path / "w.csv", rows))
    assert series.start_s == parse_utc("2021-06-01T00:00:00Z")
    assert any("without a UTC offset" in r.getMessage() for r in caplog.records)
