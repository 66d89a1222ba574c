"""The room model: energy balance, pulse-width modulation, calibration, thermostat, parameters."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from models.control.comfort import ComfortBand
from models.errors import ConfigError
from models.room.plant import Room, RoomParameters, RoomState, WeatherSample
from models.room.thermostat import Thermostat
from models.room.valve import ValveCommand, pwm_open_fraction
from models.timebase import parse_utc
from models.weather.files import read_weather
from models.weather.synthetic import synthetic_weather

from reference_weather import PAYERNE, reference_file

REPO = Path(__file__).resolve().parents[1]


class _Blinds:
    def solar_gain_factor(self, time_s: int) -> float:
        return 4.0 if (time_s // 3600) % 5 == 0 else 1.0


# -- energy balance ----------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["cooling", "heating"])
def test_energy_balance_is_exact_to_rounding(mode: str) -> None:
    start = parse_utc("2021-06-01" if mode == "cooling" else "2021-01-10")
    weather = synthetic_weather(start, 2, seed=3)
    room = Room(replace(RoomParameters(), mode=mode), initial=RoomState(24.0, 23.0, 22.0),
                blinds=_Blinds())
    rng = np.random.default_rng(5)
    fractions = rng.random(len(weather)).tolist()
    e0 = room.stored_energy_j()
    metered_kwh = 0.0
    for i, (t, temp, ghi) in enumerate(zip(weather.time_s.tolist(),
                                           weather.ambient_temperature_c.tolist(),
                                           weather.solar_irradiance_w_m2.tolist(), strict=True)):
        m = room.step(fractions[i], WeatherSample(temp, ghi), t)
        metered_kwh += m.heat_energy_kwh
    ledger = room.ledger
    stored = room.stored_energy_j() - e0
    assert stored == pytest.approx(ledger.net_in_j, rel=1e-9, abs=1e-3)
    assert metered_kwh * 3.6e6 == pytest.approx(ledger.panel_j, rel=1e-12)
    assert (ledger.panel_j < 0) == (mode == "cooling")
    assert ledger.solar_j > 0 and ledger.internal_j > 0


def test_too_few_substeps_for_a_fast_node_are_refused() -> None:
    # 1 kJ/K of air against 271 W/K (outside, mass, neighbour, open panel): a 3.7 s time
    # constant, so four 15 s Euler steps per minute diverge
    with pytest.raises(ConfigError, match=r"'substeps' = 4.*air node.*substeps >= 17"):
        RoomParameters(air_capacity_j_k=1e3)
    with pytest.raises(ConfigError, match=r"neighbor node"):
        RoomParameters(neighbor_capacity_j_k=1e4, neighbor_conditioning_w_k=1e5)
    with pytest.raises(ConfigError, match="room file"):
        RoomParameters.from_mapping({"air_capacity_j_k": 1e3}, source="room file x.toml")
    room = Room(RoomParameters(air_capacity_j_k=1e3, substeps=17, mode="cooling"))
    t0 = parse_utc("2021-07-01T10:00:00Z")
    temps = [room.step(1.0, WeatherSample(30.0, 500.0), t0 + 60 * k).room_temperature_c
             for k in range(240)]
    assert all(18.0 < x < 30.0 for x in temps)


def test_panel_power_follows_the_design_formula() -> None:
    params = replace(RoomParameters(), mode="cooling", substeps=600)
    room = Room(params, initial=RoomState.uniform(25.0))
    m = room.step(0.5, WeatherSample(25.0, 0.0), parse_utc("2021-07-01T12:00:00Z"))
    # 0.5 x 80 W/K x (18 - 25) K for 60 s, the room hardly moving in one minute
    assert m.heat_energy_kwh == pytest.approx(0.5 * 80.0 * -7.0 * 60 / 3.6e6, rel=2e-3)
    closed = Room(params, initial=RoomState.uniform(25.0)).step(
        0.0, WeatherSample(25.0, 0.0), parse_utc("2021-07-01T12:00:00Z"))
    assert closed.heat_energy_kwh == 0.0
    assert params.full_panel_power_w(25.0, "cooling") == pytest.approx(-560.0)


def test_step_refuses_bad_input() -> None:
    room = Room()
    t = parse_utc("2021-07-01")
    for bad in (1.5, -0.1, math.nan):
        with pytest.raises(ValueError, match="valve_open_fraction"):
            room.step(bad, WeatherSample(20.0, 0.0), t)
    with pytest.raises(ValueError, match="whole minute"):
        room.step(0.0, WeatherSample(20.0, 0.0), t + 30)


def test_change_over_starts_by_calendar_and_follows_the_running_mean() -> None:
    room = Room()
    assert room.supply_mode_at(parse_utc("2021-07-01")) == "cooling"
    assert room.supply_mode_at(parse_utc("2021-01-15")) == "heating"
    # 30 September, 23:30 local (CEST) is still the cooling season; 1 October 00:30 is not
    assert room.supply_mode_at(parse_utc("2021-09-30T21:30:00Z")) == "cooling"
    assert room.supply_mode_at(parse_utc("2021-09-30T22:30:00Z")) == "heating"
    # a cold spell in the cooling season: the 24 h mean falls below 12 C and the supply heats
    t = parse_utc("2021-09-01")
    modes = []
    for k in range(3 * 1440):
        modes.append(room.step(0.0, WeatherSample(14.0 if k < 600 else 4.0, 0.0),
                               t + 60 * k).supply_mode)
    assert modes[0] == "cooling" and modes[-1] == "heating"
    switch = modes.index("heating")
    assert 600 < switch < 2 * 1440
    assert room.state.supply_mode == "heating"
    assert Room(initial=room.state).supply_mode_at(t) == "heating"
    fixed = Room(replace(RoomParameters(), mode="cooling"))
    assert fixed.supply_mode_at(parse_utc("2021-01-15")) == "cooling"


# -- pulse-width modulation --------------------------------------------------------------------


def test_pwm_duty_quarter_opens_exactly_five_of_twenty_minutes() -> None:
    t0 = parse_utc("2021-07-01T10:00:00Z")
    fractions = [pwm_open_fraction(0.25, 1200, t0 + 60 * k, t0 + 60 * (k + 1))
                 for k in range(60)]
    pattern = [1.0] * 5 + [0.0] * 15
    assert fractions == pattern * 3
    assert pwm_open_fraction(0.25, 1200, t0, t0 + 1200) == 0.25


@pytest.mark.parametrize("duty", [0.0, 1.0])
def test_pwm_edges(duty: float) -> None:
    t0 = parse_utc("2021-07-01T10:07:00Z")
    assert all(pwm_open_fraction(duty, 1200, t0 + 60 * k, t0 + 60 * (k + 1)) == duty
               for k in range(45))


def test_pwm_clips_duty_and_refuses_nan_and_bad_periods() -> None:
    t0 = parse_utc("2021-07-01T10:00:00Z")
    assert pwm_open_fraction(-0.5, 1200, t0, t0 + 60) == 0.0
    assert pwm_open_fraction(-math.inf, 1200, t0, t0 + 60) == 0.0
    assert pwm_open_fraction(1.5, 1200, t0 + 900, t0 + 960) == 1.0
    # NaN must not read as "fully open"
    with pytest.raises(ValueError, match="duty is NaN"):
        pwm_open_fraction(math.nan, 1200, t0, t0 + 60)
    for period in (0, -1200, math.inf, math.nan):
        with pytest.raises(ValueError, match="period_s"):
            pwm_open_fraction(0.5, period, t0, t0 + 60)  # type: ignore[arg-type]
    for start, end in ((t0, t0), (t0, math.nan), (math.nan, t0)):
        with pytest.raises(ValueError, match="interval"):
            pwm_open_fraction(0.5, 1200, start, end)


def test_pwm_periods_align_to_the_clock_and_fractional_minutes() -> None:
    t0 = parse_utc("2021-07-01T10:20:00Z")
    # duty 0.42 of 1200 s = 504 s: eight full minutes and 24 s of the ninth
    fractions = [pwm_open_fraction(0.42, 1200, t0 + 60 * k, t0 + 60 * (k + 1))
                 for k in range(20)]
    assert fractions[:8] == [1.0] * 8
    assert fractions[8] == pytest.approx(0.4)
    assert fractions[9:] == [0.0] * 11
    # an interval that starts mid-period sees only the rest of that period's pulse
    assert pwm_open_fraction(0.5, 1200, t0 + 300, t0 + 900) == pytest.approx(0.5)
    assert pwm_open_fraction(0.5, 1200, t0 + 1140, t0 + 1260) == pytest.approx(0.5)


def test_pwm_through_the_room_meters_five_of_twenty_minutes() -> None:
    t0 = parse_utc("2021-07-01T10:00:00Z")
    room = Room(replace(RoomParameters(), mode="cooling"), initial=RoomState.uniform(26.0))
    command = ValveCommand(0.25, 1200)
    energies = [room.step(command.open_fraction(t0 + 60 * k, t0 + 60 * (k + 1)),
                          WeatherSample(25.0, 300.0), t0 + 60 * k).heat_energy_kwh
                for k in range(40)]
    cooling = [k for k, e in enumerate(energies) if e < 0.0]
    assert cooling == [0, 1, 2, 3, 4, 20, 21, 22, 23, 24]
    assert all(e == 0.0 for k, e in enumerate(energies) if k not in cooling)


def test_valve_command_validation_and_expiry() -> None:
    with pytest.raises(ConfigError, match="duty"):
        ValveCommand(1.5)
    with pytest.raises(ConfigError, match="duty"):
        ValveCommand(math.nan)
    with pytest.raises(ConfigError, match="period_s"):
        ValveCommand(0.5, 30)
    command = ValveCommand(0.5, 1200, valid_until_s=1000.0)
    assert command.valid_at(999.0) and not command.valid_at(1000.0)


# -- calibration against UMAR's measured behaviour ---------------------------------------------


@pytest.fixture(scope="module")
def payerne() -> tuple[list[int], list[float], list[float]]:
    reference_file(PAYERNE)
    w = read_weather(PAYERNE)
    return w.time_s.tolist(), w.ambient_temperature_c.tolist(), w.solar_irradiance_w_m2.tolist()


def _run(room: Room, valve: float, weather: tuple[list[int], list[float], list[float]],
         i0: int, n: int) -> list[float]:
    times, temps, ghis = weather
    return [room.step(valve, WeatherSample(temps[i], ghis[i]), times[i]).room_temperature_c
            for i in range(i0, i0 + n)]


def test_free_floating_payerne_june_stays_plausible(
    payerne: tuple[list[int], list[float], list[float]],
) -> None:
    room = Room(replace(RoomParameters(), mode="cooling"))
    temps = np.array(_run(room, 0.0, payerne, 0, len(payerne[0])))[3 * 1440 :]
    # measured figures of this model: about 23.5 / 27.0 / 32.9 C (min / mean / max)
    assert 21.0 <= temps.min() <= 25.0
    assert 25.0 <= temps.mean() <= 29.0
    assert 29.0 <= temps.max() <= 34.0


def test_full_cooling_lowers_the_room_about_two_kelvin_in_four_hours(
    payerne: tuple[list[int], list[float], list[float]],
) -> None:
    params = replace(RoomParameters(), mode="cooling")
    ambient = np.array(payerne[1]).reshape(30, 1440)
    warm_days = [d for d in range(3, 30) if ambient[d].max() >= 25.0]
    assert len(warm_days) >= 4
    room = Room(params)
    drops = []
    done = 0
    for day in warm_days:
        i0 = day * 1440 + 10 * 60  # 12:00 local, free-floating until then
        _run(room, 0.0, payerne, done, i0 - done)
        trial = Room(params, initial=room.state)
        before = trial.state.air_c
        after = _run(trial, 1.0, payerne, i0, 240)[-1]
        drops.append(before - after)
        done = i0
    assert all(1.0 <= d <= 3.5 for d in drops), drops
    assert 1.5 <= float(np.mean(drops)) <= 2.8, drops


# -- thermostat --------------------------------------------------------------------------------


def test_thermostat_cooling_hysteresis_on_comfort_band() -> None:
    thermostat = Thermostat(ComfortBand(), mode="cooling")
    day = parse_utc("2021-07-01T10:00:00Z")  # 12:00 local: upper bound 25 C
    sequence = [(24.4, 0.0), (24.5, 1.0), (24.2, 1.0), (24.0, 0.0), (24.3, 0.0), (math.nan, 0.0),
                (24.6, 1.0), (math.nan, 1.0)]
    for k, (temp, expected) in enumerate(sequence):
        assert thermostat.step(temp, day + 60 * k) == expected, (k, temp)
    night = parse_utc("2021-07-01T21:00:00Z")  # 23:00 local: upper bound 23 C
    assert thermostat.thresholds(night) == (22.5, 22.0)
    assert thermostat.step(22.2, night) == 1.0
    assert thermostat.step(21.9, night + 60) == 0.0


def test_thermostat_heating_and_change_over() -> None:
    thermostat = Thermostat(mode="heating")
    t = parse_utc("2021-01-10T10:00:00Z")
    assert thermostat.step(22.6, t) == 0.0
    assert thermostat.step(22.5, t + 60) == 1.0
    assert thermostat.step(22.9, t + 120) == 1.0
    assert thermostat.step(23.0, t + 180) == 0.0
    assert thermostat.step(21.0, t + 240) == 1.0
    # a change-over signal closes first, then applies the cooling rule
    assert thermostat.step(21.0, t + 300, supply_mode="cooling") == 0.0
    assert thermostat.step(26.0, t + 360, supply_mode="cooling") == 1.0


def test_thermostat_bounds_cache_matches_the_band() -> None:
    band = ComfortBand(day_start_h=6.5)
    thermostat = Thermostat(band)
    rng = np.random.default_rng(0)
    start = parse_utc("2021-03-27")  # across the change to summer time
    for t in sorted(start + 60 * rng.integers(0, 3 * 1440, size=300)):
        lower, upper = band.bounds(float(t))
        assert thermostat.bounds(int(t)) == (float(lower), float(upper))
    assert thermostat.bounds(start + 30.5) == (22.0, 23.0)
    with pytest.raises(ConfigError, match="hysteresis_k"):
        Thermostat(hysteresis_k=-1.0)


def test_local_hour_follows_each_zones_daylight_saving_time() -> None:
    """The band's local hour is the zone's wall clock across both changes of the year, for
    two zones whose changes fall on different days (the offsets are looked up per zone)."""
    from datetime import UTC, datetime
    from zoneinfo import ZoneInfo

    rng = np.random.default_rng(5)
    for zone in ("Europe/Zurich", "America/New_York", "Europe/Zurich"):
        band = ComfortBand(timezone=zone)
        for day in ("2021-03-13", "2021-03-27", "2021-10-30", "2021-11-06"):
            times = parse_utc(day) + 60 * rng.integers(0, 3 * 1440, size=200)
            expected = [(lambda d: d.hour + d.minute / 60)(
                datetime.fromtimestamp(int(t), tz=UTC).astimezone(ZoneInfo(zone)))
                for t in times]
            np.testing.assert_allclose(band.local_hour(times), expected, atol=1e-9)


# -- parameters --------------------------------------------------------------------------------


def test_parameters_load_from_toml_and_json(tmp_path: Path) -> None:
    assert RoomParameters.from_file(REPO / "deploy" / "room-umar.toml") == RoomParameters()
    path = tmp_path / "room.json"
    path.write_text(json.dumps({"panel_conductance_w_k": 90, "mode": "cooling"}))
    params = RoomParameters.from_file(path)
    assert params.panel_conductance_w_k == 90 and params.mode == "cooling"
    toml = tmp_path / "room.toml"
    toml.write_text('solar_aperture_m2 = 0.8\ncooling_season_start = "06-01"\n')
    assert RoomParameters.from_file(toml).solar_aperture_m2 == 0.8


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("air_capcity_j_k = 1.0\n", "unknown key.*'air_capcity_j_k'"),
        ("air_to_mass_w_k = -5.0\n", "'air_to_mass_w_k' = -5.0 outside"),
        ("supply_cooling_c = 30.0\n", "'supply_cooling_c' = 30.0 outside"),
        ('solar_aperture_m2 = "big"\n', "'solar_aperture_m2' expects a number"),
        ('mode = "frost"\n', "'mode' must be cooling, heating or auto"),
        ('cooling_season_end = "13-01"\n', "'cooling_season_end': expected 'MM-DD'"),
        ("substeps = 2.5\n", "'substeps' must be an integer"),
        ('timezone = "Mars/Olympus"\n', "'timezone'"),
        ("panel_conductance_w_k = \n", "not valid TOML"),
    ],
)
def test_bad_parameters_name_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "room.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        RoomParameters.from_file(path)


def test_models_do_not_import_the_service_layer() -> None:
    code = (
        "import sys, models.room.plant, models.weather.series, models.weather.files, "
        "models.weather.synthetic,"
        " models.weather.forecast, models.room.simdata\n"
        "bad = [m for m in ('service', 'paho', 'fastapi', 'sqlite3', 'apscheduler')"
        " if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
