"""Simulated measurement data: the room under its thermostat, exploratory excitation, disturbances.

:func:`simulate` steps the :class:`~plant.Room` minute by minute and writes the measurement
table (:data:`models.signals.TABLE_COLUMNS`) at a chosen resolution, each row stamped with the
**end** of its interval: the three temperatures at that instant (C), ``solar_irradiance`` the
mean over the interval (W/m2; ambient and irradiance as
:func:`models.weather.forecast.perfect_forecast` gives them), ``heat_energy`` the panels' kWh in
the interval (negative when cooling).

The valve follows the thermostat unless an excitation segment holds a random duty; a lost
connection, or a room more than ``safety_margin_k`` outside the band, hands it back to the
thermostat. The room first warms up on ``warmup_days`` under its thermostat. Disturbances (each
off by default): blinds opened by wind, lost connection to the actuators, sensor noise, dropouts
(empty fields) and stuck sensors. Everything random comes from
``numpy.random.default_rng([seed, stream])``, one stream per kind: the same seed gives the same
table, byte for byte.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.control.comfort import ComfortBand
from models.errors import ConfigError, DataError
from models.room.disturbances import DisturbanceProcess, Disturbances, SensorFaults, UniformStream
from models.room.plant import STEP_S, Room, RoomMode, RoomParameters, WeatherSample
from models.room.thermostat import Thermostat
from models.room.valve import ValveCommand
from models.signals import SENSOR_NAMES, TABLE_COLUMNS
from models.timebase import BASE_PERIOD_S, format_utc
from models.weather.files import read_weather
from models.weather.series import WeatherSeries, resample, temperature_at, weather_for_period
from models.weather.synthetic import synthetic_weather

log = logging.getLogger(__name__)

CSV_HEADER = TABLE_COLUMNS
@dataclass(frozen=True)
class Excitation:
    """Exploratory valve moves: random duties held for random segments.

    ``fraction`` of the segments (in expectation) hold a duty: 0 or 1 each with probability
    ``p_extreme`` / 2, otherwise uniform in [0, 1]; the rest leave the valve to the thermostat.
    Segments last a whole number of ``period_s`` between ``hold_min_minutes`` and
    ``hold_max_minutes`` and start on period boundaries.
    """

    fraction: float = 0.5
    hold_min_minutes: int = 20
    hold_max_minutes: int = 180
    period_s: int = BASE_PERIOD_S
    p_extreme: float = 0.4
    safety_margin_k: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction <= 1.0:
            raise ConfigError(f"excitation: fraction must be in [0, 1], got {self.fraction!r}")
        if not 0.0 <= self.p_extreme <= 1.0:
            raise ConfigError(f"excitation: p_extreme must be in [0, 1], got {self.p_extreme!r}")
        if self.period_s % STEP_S or not 60 <= self.period_s <= 86400:
            raise ConfigError(f"excitation: period_s must be whole minutes, got {self.period_s}")
        lo, hi = self.hold_min_minutes, self.hold_max_minutes
        if not (self.period_s <= 60 * lo <= 60 * hi):
            raise ConfigError(f"excitation: need period_s <= hold_min_minutes <= "
                              f"hold_max_minutes, got {self.period_s} s, {lo}, {hi}")
        if not (math.isfinite(self.safety_margin_k) and self.safety_margin_k >= 0.0):
            raise ConfigError(f"excitation: safety_margin_k must be >= 0, got "
                              f"{self.safety_margin_k!r}")


@dataclass(frozen=True)
class SimulationConfig:
    """What to simulate. ``mode`` overrides the room parameters' mode when given."""

    start_s: int
    days: float
    seed: int = 0
    resolution_minutes: int = 20
    mode: RoomMode | None = None
    excitation: Excitation = field(default_factory=Excitation)
    disturbances: Disturbances = field(default_factory=Disturbances)
    warmup_days: float = 3.0
    band: ComfortBand = field(default_factory=ComfortBand)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.days) and 0.0 < self.days <= 3660.0):
            raise ConfigError(f"simulation: days must be in (0, 3660], got {self.days!r}")
        if self.start_s % STEP_S:
            raise ConfigError(f"simulation: start must be a whole minute, got {self.start_s}")
        if self.resolution_minutes <= 0 or 1440 % self.resolution_minutes:
            raise ConfigError(f"simulation: resolution_minutes must divide a day, got "
                              f"{self.resolution_minutes!r}")
        if round(self.days * 1440) % self.resolution_minutes:
            raise ConfigError(f"simulation: days={self.days} is not a whole number of "
                              f"{self.resolution_minutes}-minute intervals")
        if self.mode not in (None, "cooling", "heating", "auto"):
            raise ConfigError(f"simulation: mode must be cooling, heating or auto, got "
                              f"{self.mode!r}")
        if self.seed < 0:
            raise ConfigError(f"simulation: seed must be >= 0, got {self.seed}")
        if not 0.0 <= self.warmup_days <= 60.0:
            raise ConfigError(f"simulation: warmup_days must be in [0, 60], got "
                              f"{self.warmup_days!r}")

    @property
    def minutes(self) -> int:
        return round(self.days * 1440)

    @property
    def end_s(self) -> int:
        return self.start_s + 60 * self.minutes


@dataclass(frozen=True, eq=False)
class SimulatedTable:
    """The measurement table; every array of shape (n,). ``time_s``: interval ends, UTC s."""

    time_s: NDArray[np.int64]
    room_temperature_c: NDArray[np.float64]
    neighbor_temperature_c: NDArray[np.float64]
    ambient_temperature_c: NDArray[np.float64]
    solar_irradiance_w_m2: NDArray[np.float64]
    heat_energy_kwh: NDArray[np.float64]
    resolution_s: int
    excited_fraction: float = 0.0
    """Share of the minutes whose valve followed an excitation duty."""

    def __post_init__(self) -> None:
        n = self.time_s.shape
        for key in ("room_temperature_c", "neighbor_temperature_c", "ambient_temperature_c",
                    "solar_irradiance_w_m2", "heat_energy_kwh"):
            if getattr(self, key).shape != n:
                raise DataError(f"measurement table: expected {key} of shape {n}, got "
                                f"{getattr(self, key).shape}")

    def __len__(self) -> int:
        return int(self.time_s.size)

    def columns(self) -> tuple[NDArray[np.float64], ...]:
        """The value columns in CSV_HEADER order."""
        return (self.room_temperature_c, self.neighbor_temperature_c, self.ambient_temperature_c,
                self.solar_irradiance_w_m2, self.heat_energy_kwh)


def simulate(
    weather: WeatherSeries,
    config: SimulationConfig,
    params: RoomParameters | None = None,
) -> SimulatedTable:
    """Run the room over ``config``'s period and return the measurement table.

    weather : 1-minute weather covering [config.start_s, config.end_s)
    params : the room (default: UMAR)
    """
    params = params or RoomParameters()
    if config.mode is not None:
        params = replace(params, mode=config.mode)
    if weather.step_s != STEP_S:
        raise DataError(f"simulate: weather must have a {STEP_S} s step, got {weather.step_s} s")
    w = weather.window(config.start_s, config.end_s)
    temps, ghis = w.ambient_temperature_c.tolist(), w.solar_irradiance_w_m2.tolist()
    room = _warmed_up_room(params, config, temps, ghis)
    events = DisturbanceProcess(config.disturbances, config.seed)
    room = Room(params, initial=room.state, blinds=events)
    thermostat = Thermostat(config.band)
    driver = _ExcitationDriver(config.excitation, config.seed, thermostat)
    per_row = config.resolution_minutes
    rows = config.minutes // per_row
    out = np.empty((rows, 5))
    excited = 0
    month_minutes = 30 * 1440
    t = config.start_s
    air = room.state.air_c
    i = 0
    for r in range(rows):
        energy = sun = 0.0
        for _ in range(per_row):
            mode = room.supply_mode_at(t)
            fallback = thermostat.step(air, t, supply_mode=mode)
            duty = None if events.connection_lost(t) else driver.duty(t, air)
            if duty is None:
                fraction = fallback
            else:
                fraction = duty.open_fraction(t, t + STEP_S)
                excited += 1
            m = room.step(fraction, WeatherSample(temps[i], ghis[i]), t)
            air = m.room_temperature_c
            energy += m.heat_energy_kwh
            sun += ghis[i]
            t += STEP_S
            i += 1
            if i % month_minutes == 0:
                log.info("simulated %d of %d days", i // 1440, config.minutes // 1440)
        out[r] = (air, m.neighbor_temperature_c, 0.0, sun / per_row, energy)
    times = config.start_s + 60 * per_row * np.arange(1, rows + 1, dtype=np.int64)
    out[:, 2] = temperature_at(w, times)
    out = _apply_sensor_faults(out, config, per_row)
    return SimulatedTable(times, out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4],
                            60 * per_row, excited / config.minutes)


def _warmed_up_room(params: RoomParameters, config: SimulationConfig, temps: list[float],
                    ghis: list[float]) -> Room:
    room = Room(params)
    thermostat = Thermostat(config.band)
    minutes = min(round(config.warmup_days * 1440), len(temps))
    air = room.state.air_c
    for i in range(minutes):
        t = config.start_s + 60 * i
        valve = thermostat.step(air, t, supply_mode=room.supply_mode_at(t))
        air = room.step(valve, WeatherSample(temps[i], ghis[i]), t).room_temperature_c
    return room


class _ExcitationDriver:
    """Random segments: None (thermostat) or a held pulse-width duty."""

    def __init__(self, excitation: Excitation, seed: int, thermostat: Thermostat) -> None:
        self._x = excitation
        self._draws = UniformStream(seed, 20)
        self._thermostat = thermostat
        self._until_s = -math.inf
        self._command: ValveCommand | None = None

    def duty(self, time_s: int, room_c: float) -> ValveCommand | None:
        x = self._x
        if time_s >= self._until_s:
            start = time_s - time_s % x.period_s
            lo, hi = x.hold_min_minutes * 60 // x.period_s, x.hold_max_minutes * 60 // x.period_s
            periods = lo + min(hi - lo, int(self._draws.next() * (hi - lo + 1)))
            self._until_s = start + periods * x.period_s
            self._command = None
            if self._draws.next() < x.fraction:
                u = self._draws.next()
                if u < x.p_extreme / 2:
                    duty = 0.0
                elif u < x.p_extreme:
                    duty = 1.0
                else:
                    duty = self._draws.next()
                self._command = ValveCommand(duty, x.period_s)
        if self._command is None:
            return None
        lower, upper = self._thermostat.bounds(time_s)
        if not lower - x.safety_margin_k <= room_c <= upper + x.safety_margin_k:
            return None
        return self._command


def _apply_sensor_faults(values: NDArray[np.float64], config: SimulationConfig,
                         per_row: int) -> NDArray[np.float64]:
    d = config.disturbances
    if not (d.noise or d.dropouts or d.stuck):
        return values
    faults = SensorFaults(d, config.seed, 60 * per_row)
    out = values.copy()
    for r in range(values.shape[0]):
        t = config.start_s + 60 * per_row * (r + 1)
        for c, name in enumerate(SENSOR_NAMES):
            out[r, c] = faults.measure(name, float(values[r, c]), t)
    return out


# --------------------------------------------------------------------------------------------
# output


def write_measurement_csv(table: SimulatedTable, path: str | Path) -> None:
    """Write the table as CSV (header CSV_HEADER, ISO 8601 UTC ``Z`` timestamps, NaN empty)."""
    stamps = np.datetime_as_string(table.time_s.astype("datetime64[s]"), unit="s")
    formats = ("{:.3f}", "{:.3f}", "{:.3f}", "{:.2f}", "{:.6f}")
    columns = [c.tolist() for c in table.columns()]
    path = Path(path)
    with path.open("w", encoding="utf-8", newline="") as handle:
        handle.write(",".join(CSV_HEADER) + "\n")
        lines = []
        for r, stamp in enumerate(stamps.tolist()):
            fields = [stamp + "Z"]
            for fmt, col in zip(formats, columns, strict=True):
                v = col[r]
                fields.append(fmt.format(v) if v == v else "")
            lines.append(",".join(fields))
            if len(lines) >= 10000:
                handle.write("\n".join(lines) + "\n")
                lines = []
        if lines:
            handle.write("\n".join(lines) + "\n")


def summarize(table: SimulatedTable, **extra: Any) -> dict[str, Any]:
    """A small JSON-serialisable summary: rows, period, temperature statistics, energies."""

    def stats(values: NDArray[np.float64]) -> dict[str, float | None]:
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            return {"mean": None, "min": None, "max": None}
        return {"mean": round(float(finite.mean()), 3), "min": round(float(finite.min()), 3),
                "max": round(float(finite.max()), 3)}

    energy = table.heat_energy_kwh[np.isfinite(table.heat_energy_kwh)]
    return {
        "rows": len(table),
        "start": format_utc(int(table.time_s[0]) - table.resolution_s),
        "end": format_utc(int(table.time_s[-1])),
        "resolution_minutes": table.resolution_s // 60,
        "room_temperature_c": stats(table.room_temperature_c),
        "neighbor_temperature_c": stats(table.neighbor_temperature_c),
        "ambient_temperature_c": stats(table.ambient_temperature_c),
        "solar_irradiance_w_m2": stats(table.solar_irradiance_w_m2),
        "cooling_energy_kwh": round(float(-energy[energy < 0].sum()), 3),
        "heating_energy_kwh": round(float(energy[energy > 0].sum()), 3),
        "heat_energy_kwh": round(float(energy.sum()), 3),
        "missing_values": int(sum(int(np.count_nonzero(~np.isfinite(c)))
                                  for c in table.columns())),
        "excited_fraction": round(table.excited_fraction, 4),
        **extra,
    }


def summary_path(csv_path: str | Path) -> Path:
    """Where the summary of ``data.csv`` goes: ``data.summary.json`` next to it."""
    path = Path(csv_path)
    return path.with_name(path.stem + ".summary.json")


def write_summary(summary: dict[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")




def weather_for_simulation(
    path: str | Path | None, start_s: int, end_s: int, seed: int
) -> tuple[WeatherSeries, str]:
    """1-minute weather over [start_s, end_s) and a description of where it came from.

    With a file: read it (CSV or EPW), map the period onto it by the rule of
    :func:`models.weather.series.weather_for_period` and resample to 1 minute. Without: synthetic
    weather of ``seed`` (:func:`models.weather.synthetic.synthetic_weather`).
    """
    if path is None:
        days = (end_s - start_s) / 86400.0
        return synthetic_weather(start_s, days, seed), f"synthetic (seed {seed})"
    series = read_weather(path)
    mapped = weather_for_period(series, start_s, end_s)
    minute = resample(mapped, STEP_S).window(start_s, end_s)
    return minute, str(path)
