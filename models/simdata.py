"""Simulated measurement data: the room under its thermostat, exploratory excitation, disturbances.

:func:`simulate` steps the :class:`~models.room.Room` minute by minute and writes the measurement
table of the design notes at a chosen resolution. A row's ``time_s`` is the **end** of its interval;
its columns are:

- ``room_temperature``, ``neighbor_temperature``, ``ambient_temperature``: readings at the end of
  the interval, C (ambient: the weather's temperature at that instant, linear between minutes);
- ``solar_irradiance``: mean over the interval, W/m2 global horizontal (ambient and irradiance as
  :func:`models.forecast.perfect_forecast` forecasts them);
- ``heat_energy``: kWh delivered by the panels in the interval, negative when cooling.

Valve operation, minute by minute: the thermostat (the room's standard operation) unless an
excitation segment holds a random pulse-width duty (so that the data carry information about the
input); a lost connection hands the valve back to the thermostat, and so does a room more than
``safety_margin_k`` outside the comfort band (excitation explores, it does not let the room run
away).

Before the first row the room is warmed up on the first ``warmup_days`` of the period under its
thermostat, so the data start from a plausible state rather than a uniform one.

Disturbances (each off by default, each with its own random stream derived from the seed):
blinds opened by wind (solar gains ``blinds_gain_factor`` times higher for hours), lost connection
to the actuators, sensor noise, dropouts (empty fields in the table, missing messages over MQTT)
and stuck sensors (the last value repeated for hours).

Everything random comes from ``numpy.random.default_rng([seed, stream])``: the same seed gives the
same table, byte for byte.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.comfort import ComfortBand
from models.errors import ConfigError, DataError
from models.room import (
    STEP_S,
    Room,
    RoomMode,
    RoomParameters,
    Thermostat,
    ValveCommand,
    WeatherSample,
)
from models.weather import (
    WeatherSeries,
    format_utc,
    resample,
    temperature_at,
    weather_for_period,
)
from models.weather_files import read_weather
from models.weather_synthetic import synthetic_weather

log = logging.getLogger(__name__)

CSV_HEADER = (
    "timestamp",
    "room_temperature",
    "neighbor_temperature",
    "ambient_temperature",
    "solar_irradiance",
    "heat_energy",
)
SENSOR_NAMES = CSV_HEADER[1:]
DISTURBANCE_NAMES = ("blinds", "connection-loss", "noise", "dropouts", "stuck")
_NOISY = frozenset({"room_temperature", "neighbor_temperature", "ambient_temperature",
                    "solar_irradiance"})


def _span(lo: float, hi: float) -> Any:
    return field(default=(lo, hi))


@dataclass(frozen=True)
class Disturbances:
    """Which disturbances happen, how often and how strongly. Rates are expected events per day."""

    blinds: bool = False
    blinds_per_day: float = 0.15
    blinds_duration_h: tuple[float, float] = _span(2.0, 6.0)
    blinds_gain_factor: float = 4.0
    connection_loss: bool = False
    connection_loss_per_day: float = 0.2
    connection_loss_duration_h: tuple[float, float] = _span(0.5, 4.0)
    noise: bool = False
    noise_temperature_k: float = 0.05
    noise_irradiance_rel: float = 0.02
    dropouts: bool = False
    dropout_probability: float = 0.01
    stuck: bool = False
    stuck_per_day: float = 0.05
    stuck_duration_h: tuple[float, float] = _span(1.0, 12.0)

    def __post_init__(self) -> None:
        for key in ("blinds_per_day", "connection_loss_per_day", "stuck_per_day",
                    "noise_temperature_k", "noise_irradiance_rel"):
            value = getattr(self, key)
            if not (math.isfinite(value) and 0.0 <= value <= 1000.0):
                raise ConfigError(f"disturbances: {key} must be in [0, 1000], got {value!r}")
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise ConfigError(f"disturbances: dropout_probability must be in [0, 1], got "
                              f"{self.dropout_probability!r}")
        if not (math.isfinite(self.blinds_gain_factor) and self.blinds_gain_factor >= 1.0):
            raise ConfigError(f"disturbances: blinds_gain_factor must be >= 1, got "
                              f"{self.blinds_gain_factor!r}")
        for key in ("blinds_duration_h", "connection_loss_duration_h", "stuck_duration_h"):
            lo, hi = getattr(self, key)
            if not (0.0 < lo <= hi <= 24.0 * 30):
                raise ConfigError(f"disturbances: {key} must be 0 < min <= max <= 720 h, got "
                                  f"({lo}, {hi})")

    @classmethod
    def from_names(cls, names: Iterable[str], **overrides: Any) -> Disturbances:
        """Switch on the named disturbances (``all`` for every one of DISTURBANCE_NAMES)."""
        on: dict[str, Any] = {}
        for name in names:
            if name == "all":
                on.update({n.replace("-", "_"): True for n in DISTURBANCE_NAMES})
            elif name in DISTURBANCE_NAMES:
                on[name.replace("-", "_")] = True
            else:
                raise ConfigError(f"unknown disturbance {name!r}; expected one of "
                                  f"{', '.join(DISTURBANCE_NAMES)} or all")
        return cls(**{**on, **overrides})

    @property
    def enabled(self) -> tuple[str, ...]:
        return tuple(n for n in DISTURBANCE_NAMES if getattr(self, n.replace("-", "_")))


class _Uniforms:
    """Uniform [0, 1) draws from one seeded Generator, fetched in blocks for scalar loops."""

    def __init__(self, seed: int, stream: int) -> None:
        self._rng = np.random.default_rng([seed, stream])
        self._block: list[float] = []
        self._i = 0

    def next(self) -> float:
        if self._i >= len(self._block):
            self._block = self._rng.random(4096).tolist()
            self._i = 0
        self._i += 1
        return self._block[self._i - 1]

    def normal(self) -> float:
        # Box-Muller on two uniforms keeps every draw on the one stream
        u = 1.0 - self.next()
        return math.sqrt(-2.0 * math.log(u)) * math.cos(2.0 * math.pi * self.next())


class _EventProcess:
    """On/off events: each minute an event starts with probability rate/1440 (if none is on)."""

    def __init__(self, enabled: bool, per_day: float, duration_h: tuple[float, float],
                 draws: _Uniforms) -> None:
        self._enabled = enabled and per_day > 0.0
        self._p = per_day / 1440.0
        self._lo_s, self._hi_s = duration_h[0] * 3600.0, duration_h[1] * 3600.0
        self._draws = draws
        self._minute: int | None = None
        self._until_s = -math.inf
        self._on = False

    def active(self, time_s: float) -> bool:
        if not self._enabled:
            return False
        minute = int(time_s // 60)
        if self._minute is None:
            self._minute = minute - 1
        if minute < self._minute:
            raise ValueError(f"disturbances: time went backwards to {format_utc(time_s)}")
        while self._minute < minute:
            self._minute += 1
            t = self._minute * 60.0
            if t >= self._until_s and self._draws.next() < self._p:
                self._until_s = t + self._lo_s + (self._hi_s - self._lo_s) * self._draws.next()
            self._on = t < self._until_s
        return self._on


class DisturbanceProcess:
    """Blinds and connection events in simulated time; a :class:`~models.room.SolarGainModifier`.

    Ask in non-decreasing time; every minute is drawn once, whatever the order of the questions.
    """

    def __init__(self, config: Disturbances, seed: int) -> None:
        self.config = config
        self._blinds = _EventProcess(config.blinds, config.blinds_per_day,
                                     config.blinds_duration_h, _Uniforms(seed, 10))
        self._connection = _EventProcess(config.connection_loss, config.connection_loss_per_day,
                                         config.connection_loss_duration_h, _Uniforms(seed, 11))

    def solar_gain_factor(self, time_s: int) -> float:
        return self.config.blinds_gain_factor if self._blinds.active(time_s) else 1.0

    def blinds_open(self, time_s: float) -> bool:
        return self._blinds.active(time_s)

    def connection_lost(self, time_s: float) -> bool:
        return self._connection.active(time_s)


class SensorFaults:
    """Noise, dropouts and stuck values of the sensors, one reading at a time.

    Parameters
    ----------
    config : Disturbances
    seed : int
    interval_s : int
        Time between two readings of a sensor (sets the per-reading chance of getting stuck).
    """

    def __init__(self, config: Disturbances, seed: int, interval_s: int,
                 names: Sequence[str] = SENSOR_NAMES) -> None:
        self.config = config
        self._draws = {name: _Uniforms(seed, 30 + i) for i, name in enumerate(names)}
        self._p_stuck = config.stuck_per_day * interval_s / 86400.0
        self._stuck: dict[str, tuple[float, float]] = {}  # name -> (until_s, value)
        self._last: dict[str, float] = {}

    def measure(self, name: str, value: float, time_s: float) -> float:
        """The reading of sensor ``name`` whose true value is ``value``; NaN for a dropout."""
        c = self.config
        draws = self._draws[name]
        if c.stuck and name in _NOISY:
            until, stuck_value = self._stuck.get(name, (-math.inf, math.nan))
            if time_s < until:
                return stuck_value
            if name in self._last and draws.next() < self._p_stuck:
                lo, hi = c.stuck_duration_h
                until = time_s + 3600.0 * (lo + (hi - lo) * draws.next())
                self._stuck[name] = (until, self._last[name])
                return self._last[name]
        reading = value
        if c.noise and name in _NOISY:
            if name == "solar_irradiance":
                reading = max(0.0, reading * (1.0 + c.noise_irradiance_rel * draws.normal()))
            else:
                reading += c.noise_temperature_k * draws.normal()
        if c.dropouts and draws.next() < c.dropout_probability:
            return math.nan
        self._last[name] = reading
        return reading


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
    period_s: int = 1200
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

    Parameters
    ----------
    weather : WeatherSeries
        1-minute weather covering [config.start_s, config.end_s).
    config : SimulationConfig
    params : RoomParameters, optional
        UMAR defaults if omitted.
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
        self._draws = _Uniforms(seed, 20)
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
    :func:`models.weather.weather_for_period` and resample to 1 minute. Without: synthetic
    weather of ``seed`` (:func:`models.weather_synthetic.synthetic_weather`).
    """
    if path is None:
        days = (end_s - start_s) / 86400.0
        return synthetic_weather(start_s, days, seed), f"synthetic (seed {seed})"
    series = read_weather(path)
    mapped = weather_for_period(series, start_s, end_s)
    minute = resample(mapped, STEP_S).window(start_s, end_s)
    return minute, str(path)
