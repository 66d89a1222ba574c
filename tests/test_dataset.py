"""Tests of models.icnn.dataset: reading, validating and resampling the measurement table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.errors import DataError
from models.icnn import dataset

HEADER = ",".join(dataset.COLUMNS)
T0 = 1748736000  # 2025-06-01T00:00:00Z


def stamp(time_s: float) -> str:
    return str(np.datetime64(int(time_s), "s")) + "Z"


def table_text(interval_min: int, rows: int, *, start_s: int = T0, header: str = HEADER) -> str:
    """Rows ending at start + k * interval: room 22 + 0.01 k, solar 10 k, heat -0.001 k."""
    lines = [header]
    for k in range(1, rows + 1):
        t = start_s + 60 * interval_min * k
        lines.append(f"{stamp(t)},{22 + 0.01 * k:.4f},23.0,15.0,{10.0 * k:.1f},{-0.001 * k:.4f}")
    return "\n".join(lines) + "\n"


def write(tmp_path: Path, text: str, name: str = "m.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_one_minute_rows_resample_to_the_base_grid(tmp_path: Path) -> None:
    data = dataset.load_base_grid(write(tmp_path, table_text(1, 120)))
    g = data.grid
    # the first row covers (T0, T0 + 60]: grid starts at T0; instants T0, +20, .., +120 min
    assert g.start_s == T0 and len(g) == 7
    # temperature at t_j is the row ending at t_j: k = 20 j
    np.testing.assert_allclose(g.room_temperature_c[1:], 22 + 0.01 * 20 * np.arange(1, 7))
    assert np.isnan(g.room_temperature_c[0])  # before the first row
    # interval (t_j, t_{j+1}] holds rows k = 20 j + 1 .. 20 j + 20
    k = 20 * np.arange(6)[:, None] + np.arange(1, 21)[None, :]
    np.testing.assert_allclose(g.solar_irradiance_w_m2[:6], (10.0 * k).mean(axis=1))
    np.testing.assert_allclose(g.heat_energy_kwh[:6], (-0.001 * k).sum(axis=1), atol=1e-12)
    assert np.isnan(g.heat_energy_kwh[6])  # after the last row
    s = data.summary
    assert s.rows_read == 120 and s.nominal_interval_s == 60.0 and s.row_gaps == 0
    assert s.first_timestamp == "2025-06-01T00:01:00Z"


def test_hourly_rows_are_spread_over_the_grid_intervals(tmp_path: Path) -> None:
    g = dataset.load_base_grid(write(tmp_path, table_text(60, 4))).grid
    assert g.start_s == T0 and len(g) == 13
    # heat of the row ending at 01:00 (-0.001 kWh) is split evenly over its three intervals
    np.testing.assert_allclose(g.heat_energy_kwh[:3], -0.001 / 3)
    np.testing.assert_allclose(g.solar_irradiance_w_m2[3:6], 20.0)
    # temperatures between rows are interpolated linearly: 22.01 at 01:00, 22.02 at 02:00
    assert g.room_temperature_c[4] == pytest.approx(22.01 + 0.01 / 3)


def test_short_temperature_gap_is_filled_and_heat_gap_is_missing(tmp_path: Path) -> None:
    lines = table_text(10, 30).splitlines()
    del lines[7:11]  # rows ending 01:10 .. 01:40 are lost: a 50-minute gap
    data = dataset.load_base_grid(write(tmp_path, "\n".join(lines) + "\n"))
    g, s = data.grid, data.summary
    assert s.row_gaps == 1
    j = (np.arange(len(g)) * 20 == 80).nonzero()[0][0]  # 01:20, inside the gap
    assert np.isfinite(g.room_temperature_c[j])
    assert s.filled["room_temperature"] == 2  # 01:20 and 01:40
    assert np.isnan(g.heat_energy_kwh[3]) and np.isnan(g.heat_energy_kwh[4])
    assert np.isfinite(g.heat_energy_kwh[2]) and np.isfinite(g.heat_energy_kwh[5])
    assert s.filled["heat_energy"] == 0


def test_irradiance_gaps_are_filled_inside_the_grid_and_left_at_its_ends(tmp_path: Path) -> None:
    text = table_text(20, 10)
    for line in (2, 5, 11):  # the first, an inner and the last row lose their irradiance
        text = replace_cell(text, line, 4, "")
    data = dataset.load_base_grid(write(tmp_path, text))
    solar = data.grid.solar_irradiance_w_m2  # interval j holds row j + 1
    assert np.isnan(solar[0]) and np.isnan(solar[9])
    assert solar[3] == pytest.approx(0.5 * (solar[2] + solar[4]))
    assert data.summary.filled["solar_irradiance"] == 1


def test_long_gap_gives_missing_temperatures(tmp_path: Path) -> None:
    lines = table_text(10, 40).splitlines()
    del lines[7:20]  # 130 minutes lost
    data = dataset.load_base_grid(write(tmp_path, "\n".join(lines) + "\n"), max_gap_minutes=60)
    assert data.summary.filled["room_temperature"] == 0
    assert np.isnan(data.grid.room_temperature_c[5])


def test_empty_cells_are_missing_values(tmp_path: Path) -> None:
    lines = table_text(20, 6).splitlines()
    lines[3] = lines[3].split(",")[0] + ",,23.0,15.0,NaN,"
    g = dataset.load_base_grid(write(tmp_path, "\n".join(lines) + "\n"), max_gap_minutes=0).grid
    assert np.isnan(g.room_temperature_c[3]) and np.isnan(g.heat_energy_kwh[2])
    assert np.isnan(g.solar_irradiance_w_m2[2])


def test_timestamps_with_offset_are_converted_to_utc(tmp_path: Path) -> None:
    text = (
        HEADER
        + "\n2025-06-01T02:20:00+02:00,22,23,15,0,0\n2025-06-01T02:40:00+02:00,22,23,15,0,0\n"
    )
    table = dataset.read_measurement_table(write(tmp_path, text))
    assert table.time_s[0] == T0 + 1200


def test_extra_columns_and_column_order_are_accepted(tmp_path: Path) -> None:
    text = (
        "note,heat_energy,timestamp,solar_irradiance,ambient_temperature,"
        "neighbor_temperature,room_temperature\n"
        f"a,-0.1,{stamp(T0 + 1200)},5,15,23,22\nb,-0.2,{stamp(T0 + 2400)},6,15,23,22.5\n"
    )
    table = dataset.read_measurement_table(write(tmp_path, text))
    assert table.heat_energy_kwh.tolist() == [-0.1, -0.2]
    assert table.room_temperature_c.tolist() == [22.0, 22.5]


def bad(tmp_path: Path, text: str) -> str:
    with pytest.raises(DataError) as info:
        dataset.read_measurement_table(write(tmp_path, text))
    return str(info.value)


def replace_cell(text: str, line: int, column: int, value: str) -> str:
    lines = text.splitlines()
    cells = lines[line - 1].split(",")
    cells[column] = value
    lines[line - 1] = ",".join(cells)
    return "\n".join(lines) + "\n"


def test_misnamed_column_is_named_with_a_suggestion(tmp_path: Path) -> None:
    msg = bad(tmp_path, table_text(20, 3, header=HEADER.replace("room_temperature", "room_temp")))
    assert "'room_temperature'" in msg and "'room_temp'" in msg and "line 1" in msg


def test_missing_column_is_named(tmp_path: Path) -> None:
    lines = [",".join(line.split(",")[:-1]) for line in table_text(20, 3).splitlines()]
    msg = bad(tmp_path, "\n".join(lines) + "\n")
    assert "'heat_energy'" in msg and "line 1" in msg


@pytest.mark.parametrize(
    ("line", "column", "value", "expected"),
    [
        pytest.param(4, 0, "01/06/2025 01:00", ("'timestamp'", "01/06/2025 01:00"),
                     id="unparseable timestamp"),
        pytest.param(5, 0, stamp(T0 + 1200), ("'timestamp'", "earlier"),
                     id="decreasing timestamp"),
        pytest.param(4, 0, stamp(T0 + 2 * 1200), ("'timestamp'", "duplicates"),
                     id="duplicated timestamp"),
        pytest.param(4, 0, stamp(T0 + 2 * 1200 + 30), ("'timestamp'", "at least 60 s"),
                     id="rows closer than a minute"),
        pytest.param(3, 2, "warm", ("'neighbor_temperature'", "'warm'"), id="non-numeric cell"),
        pytest.param(6, 1, "295.15", ("'room_temperature'", "Kelvin"), id="Kelvin temperature"),
        pytest.param(2, 5, "-150", ("'heat_energy'", "Wh instead of kWh"), id="heat in Wh"),
        pytest.param(3, 4, "2500", ("'solar_irradiance'",), id="implausible irradiance"),
    ],
)
def test_a_bad_cell_is_refused_naming_its_line_and_column(
    tmp_path: Path, line: int, column: int, value: str, expected: tuple[str, ...]
) -> None:
    msg = bad(tmp_path, replace_cell(table_text(20, 5), line, column, value))
    assert f"line {line}" in msg
    for text in expected:
        assert text in msg


@pytest.mark.parametrize("column", [0, 2], ids=["timestamp", "number"])
def test_a_huge_bad_cell_is_quoted_cut_short(tmp_path: Path, column: int) -> None:
    msg = bad(tmp_path, replace_cell(table_text(20, 5), 3, column, "9" * 4000 + "x"))
    assert "line 3" in msg and "(4001 characters)" in msg and len(msg) < 300, msg[:400]


def test_short_row_names_the_missing_column(tmp_path: Path) -> None:
    lines = table_text(20, 4).splitlines()
    lines[2] = ",".join(lines[2].split(",")[:4])
    msg = bad(tmp_path, "\n".join(lines) + "\n")
    assert "line 3" in msg and "'solar_irradiance'" in msg


def test_missing_file_and_empty_file(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="cannot open"):
        dataset.read_measurement_table(tmp_path / "absent.csv")
    assert "empty file" in bad(tmp_path, "")


def test_binary_file_is_refused_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "m.csv"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8)
    with pytest.raises(DataError, match="not a UTF-8 text file") as info:
        dataset.read_measurement_table(path)
    assert "\n" not in str(info.value)
    # valid UTF-8 with NUL bytes (another kind of binary) is refused as well
    nul = write(tmp_path, HEADER + "\n" + "\0" * 64 + "\n", "nul.csv")
    with pytest.raises(DataError, match="line 2") as info:
        dataset.read_measurement_table(nul)
    assert "\n" not in str(info.value)


def test_timestamps_without_offset_are_read_as_utc_and_logged(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    text = table_text(20, 6).replace("Z,", ",")
    with caplog.at_level("WARNING"):
        naive = dataset.read_measurement_table(write(tmp_path, text))
    aware = dataset.read_measurement_table(write(tmp_path, table_text(20, 6), "z.csv"))
    np.testing.assert_array_equal(naive.time_s, aware.time_s)
    message = " ".join(r.getMessage() for r in caplog.records)
    assert "6 timestamp(s) without a UTC offset" in message and "line 2" in message
    assert "read as UTC" in message
