"""Simulated measurement data: the table, reproducibility, excitation, disturbances, the CLI."""

from __future__ import annotations

import csv
import itertools
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from models.errors import ConfigError, DataError
from models.room.disturbances import DisturbanceProcess, Disturbances, SensorFaults
from models.room.plant import RoomParameters
from models.room.simdata import (
    CSV_HEADER,
    Excitation,
    SimulatedTable,
    SimulationConfig,
    simulate,
    summarize,
    weather_for_simulation,
    write_measurement_csv,
)
from models.timebase import format_utc, parse_utc
from models.weather.forecast import perfect_forecast
from models.weather.series import WeatherSeries
from models.weather.synthetic import synthetic_weather
from service.cli import main

from reference_weather import BASEL, PAYERNE, reference_file

JUNE = parse_utc("2021-06-10")


@pytest.fixture(scope="module")
def june_weather() -> WeatherSeries:
    return synthetic_weather(JUNE, 4, seed=1)


def _table(weather: WeatherSeries, **kw: Any) -> SimulatedTable:
    config = SimulationConfig(start_s=JUNE, days=kw.pop("days", 3), seed=kw.pop("seed", 11), **kw)
    return simulate(weather, config)


def test_table_shape_timestamps_and_signs(june_weather: WeatherSeries) -> None:
    table = _table(june_weather, mode="cooling")
    assert len(table) == 3 * 72
    assert table.time_s[0] == JUNE + 1200  # end of the first interval
    assert np.all(np.diff(table.time_s) == 1200)
    assert np.all(table.heat_energy_kwh <= 0.0)
    assert table.heat_energy_kwh.min() < -0.05
    assert 18.0 < table.room_temperature_c.min() and table.room_temperature_c.max() < 30.0
    assert 0.3 < table.excited_fraction < 0.7
    # ambient at the interval end, irradiance the interval mean, as the forecasts give them
    forecast = perfect_forecast(june_weather, JUNE, 3 * 86400)
    assert np.allclose(table.ambient_temperature_c[:-1], forecast.ambient_temperature_c[:-1])
    assert np.allclose(table.solar_irradiance_w_m2, forecast.solar_irradiance_w_m2)


def test_same_seed_same_data_other_seed_other_data(june_weather: WeatherSeries) -> None:
    a = _table(june_weather, seed=3)
    b = _table(june_weather, seed=3)
    c = _table(june_weather, seed=4)
    for x, y in zip(a.columns(), b.columns(), strict=True):
        assert np.array_equal(x, y)
    assert not np.array_equal(a.heat_energy_kwh, c.heat_energy_kwh)


def test_minute_rows_aggregate_to_twenty_minute_rows(june_weather: WeatherSeries) -> None:
    coarse = _table(june_weather, days=1)
    fine = _table(june_weather, days=1, resolution_minutes=1)
    assert len(fine) == 1440
    assert np.allclose(fine.heat_energy_kwh.reshape(-1, 20).sum(axis=1), coarse.heat_energy_kwh)
    assert np.allclose(fine.room_temperature_c[19::20], coarse.room_temperature_c)
    assert np.allclose(fine.ambient_temperature_c[19::20], coarse.ambient_temperature_c)
    assert np.allclose(fine.solar_irradiance_w_m2.reshape(-1, 20).mean(axis=1),
                       coarse.solar_irradiance_w_m2)


def test_without_excitation_the_thermostat_holds_the_band(june_weather: WeatherSeries) -> None:
    table = _table(june_weather, mode="cooling", excitation=Excitation(fraction=0.0))
    assert table.excited_fraction == 0.0
    assert table.room_temperature_c.max() < 25.5
    # on/off operation: a 20-minute interval is metered fully open, closed, or in between
    assert np.any(table.heat_energy_kwh == 0.0) and np.any(table.heat_energy_kwh < 0.0)


def test_heating_season_heats() -> None:
    start = parse_utc("2021-01-10")
    weather = synthetic_weather(start, 2, seed=2)
    table = simulate(weather, SimulationConfig(start_s=start, days=2, seed=1))
    assert np.all(table.heat_energy_kwh >= 0.0)
    assert table.heat_energy_kwh.sum() > 1.0
    assert table.room_temperature_c.min() > 19.0


def test_disturbances_change_the_data(june_weather: WeatherSeries) -> None:
    base = _table(june_weather, excitation=Excitation(fraction=1.0))
    blinds = _table(june_weather, excitation=Excitation(fraction=1.0),
                    disturbances=Disturbances(blinds=True, blinds_per_day=20.0))
    assert blinds.room_temperature_c.mean() > base.room_temperature_c.mean() + 0.2
    lost = _table(june_weather, excitation=Excitation(fraction=1.0),
                  disturbances=Disturbances(connection_loss=True, connection_loss_per_day=20.0))
    assert lost.excited_fraction < base.excited_fraction - 0.2
    faulty = _table(june_weather, disturbances=Disturbances.from_names(["noise", "dropouts"],
                                                                      dropout_probability=0.1))
    clean = _table(june_weather)
    assert np.isnan(faulty.room_temperature_c).sum() > 5
    both = np.isfinite(faulty.room_temperature_c)
    residual = faulty.room_temperature_c[both] - clean.room_temperature_c[both]
    assert 0.02 < residual.std() < 0.1


def test_stuck_sensor_repeats_its_last_value() -> None:
    faults = SensorFaults(Disturbances(stuck=True, stuck_per_day=500.0, stuck_duration_h=(1, 1)),
                          seed=0, interval_s=60)
    readings = [faults.measure("room_temperature", 20.0 + 0.01 * k, 60.0 * k) for k in range(600)]
    repeats = sum(1 for a, b in itertools.pairwise(readings) if a == b)
    assert repeats > 100
    assert faults.measure("heat_energy", -0.01, 0.0) == -0.01  # meters do not stick


def test_disturbance_events_are_seeded_and_ordered() -> None:
    config = Disturbances(blinds=True, blinds_per_day=10.0)
    a, b = DisturbanceProcess(config, 5), DisturbanceProcess(config, 5)
    times = [JUNE + 60 * k for k in range(2880)]
    pattern = [a.blinds_open(t) for t in times]
    assert pattern == [b.solar_gain_factor(t) > 1.0 for t in times]
    assert 0 < sum(pattern) < len(pattern)
    with pytest.raises(ValueError, match="backwards"):
        a.blinds_open(JUNE)
    with pytest.raises(ConfigError, match="unknown disturbance 'hail'"):
        Disturbances.from_names(["hail"])
    assert set(Disturbances.from_names(["all"]).enabled) == {
        "blinds", "connection-loss", "noise", "dropouts", "stuck"}


def test_configuration_errors_name_the_setting(june_weather: WeatherSeries) -> None:
    with pytest.raises(ConfigError, match="resolution_minutes"):
        SimulationConfig(start_s=JUNE, days=1, resolution_minutes=7)
    with pytest.raises(ConfigError, match="days"):
        SimulationConfig(start_s=JUNE, days=-1)
    with pytest.raises(ConfigError, match="fraction"):
        Excitation(fraction=2.0)
    with pytest.raises(DataError, match="not inside the series"):
        simulate(june_weather, SimulationConfig(start_s=JUNE, days=5))


def test_csv_has_the_contract_header_and_empty_missing_values(
    tmp_path: Path, june_weather: WeatherSeries
) -> None:
    table = _table(june_weather, days=1, disturbances=Disturbances(dropouts=True,
                                                                   dropout_probability=0.2))
    path = tmp_path / "d.csv"
    write_measurement_csv(table, path)
    with path.open() as handle:
        rows = list(csv.reader(handle))
    assert tuple(rows[0]) == CSV_HEADER
    assert rows[0] == ["timestamp", "room_temperature", "neighbor_temperature",
                       "ambient_temperature", "solar_irradiance", "heat_energy"]
    assert rows[1][0] == format_utc(JUNE + 1200) == "2021-06-10T00:20:00Z"
    assert len(rows) == 73
    assert any("" in row[1:] for row in rows[1:])
    summary = summarize(table)
    assert summary["rows"] == 72 and summary["missing_values"] > 0
    json.dumps(summary)


def test_weather_for_simulation_from_files() -> None:
    reference_file(BASEL)
    start = parse_utc("2021-12-31")
    weather, source = weather_for_simulation(BASEL, start, start + 2 * 86400, seed=0)
    assert weather.step_s == 60 and len(weather) == 2880 and source == str(BASEL)
    assert np.all(np.isfinite(weather.ambient_temperature_c))


# -- the command line --------------------------------------------------------------------------


def test_simulate_data_cli_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "out" / "data.csv"
    rc = main(["simulate-data", "--out", str(out), "--start", "2021-07-01", "--days", "3",
               "--seed", "5", "--disturbance", "noise"])
    assert rc == 0
    rows = list(csv.reader(out.read_text().splitlines()))
    assert len(rows) == 1 + 3 * 72
    summary = json.loads((tmp_path / "out" / "data.summary.json").read_text())
    assert summary["rows"] == 216
    assert summary["start"] == "2021-07-01T00:00:00Z" and summary["end"] == "2021-07-04T00:00:00Z"
    assert summary["cooling_energy_kwh"] > 0.0 and summary["heating_energy_kwh"] == 0.0
    assert summary["disturbances"] == ["noise"]
    again = tmp_path / "again.csv"
    main(["simulate-data", "--out", str(again), "--start", "2021-07-01", "--days", "3",
          "--seed", "5", "--disturbance", "noise"])
    assert again.read_bytes() == out.read_bytes()


def test_simulate_data_cli_with_a_weather_file(tmp_path: Path) -> None:
    reference_file(PAYERNE)
    out = tmp_path / "p.csv"
    rc = main(["simulate-data", "--weather", str(PAYERNE), "--out", str(out), "--start",
               "2021-06-22", "--days", "1", "--resolution-minutes", "1", "--mode", "cooling"])
    assert rc == 0
    rows = list(csv.reader(out.read_text().splitlines()))
    assert len(rows) == 1 + 1440
    assert rows[-1][0] == "2021-06-23T00:00:00Z"


def test_simulate_data_cli_reports_user_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if PAYERNE.is_file():
        rc = main(["simulate-data", "--weather", str(PAYERNE), "--out", str(tmp_path / "x.csv"),
                   "--start", "2021-01-01", "--days", "2"])
        assert rc == 2
        assert "not a full typical year" in capsys.readouterr().err
    room = tmp_path / "room.toml"
    room.write_text("panel_conductance_w_k = -1\n")
    rc = main(["simulate-data", "--room", str(room), "--out", str(tmp_path / "y.csv"),
               "--days", "1"])
    assert rc == 2
    assert "'panel_conductance_w_k'" in capsys.readouterr().err
    rc = main(["simulate-data", "--start", "someday", "--out", str(tmp_path / "z.csv")])
    assert rc == 2
    assert "someday" in capsys.readouterr().err


def test_room_parameters_reach_the_simulation(june_weather: WeatherSeries) -> None:
    config = SimulationConfig(start_s=JUNE, days=1, seed=1, mode="cooling")
    strong = simulate(june_weather, config, replace(RoomParameters(), panel_conductance_w_k=160))
    normal = simulate(june_weather, config)
    assert strong.heat_energy_kwh.sum() != normal.heat_energy_kwh.sum()
