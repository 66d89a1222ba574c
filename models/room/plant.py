"""The simulated UMAR bedroom (the plant); its thermostat and valve live in their own modules.

A resistance-capacitance network stepped at one minute: nodes ``air`` and ``mass`` (the building
mass with the ceiling slab that carries the panels) are the bedroom; ``neighbor`` is the living
room next door, held near its setpoint by its own ideal proportional panels, a boundary of the
bedroom. Heat flows into the bedroom, W:

- outside: ``air_to_outside_w_k * (T_amb - T_air) + mass_to_outside_w_k * (T_amb - T_mass)``;
- neighbour: ``air_to_neighbor_w_k * (T_neighbor - T_air)``;
- sun: ``solar_aperture_m2 * GHI * blinds_factor``, ``solar_to_air_fraction`` to the air, the
  rest to the mass;
- people and appliances: ``internal_gain_w``, plus ``occupied_extra_gain_w`` from
  ``occupied_start_h`` to ``occupied_end_h`` local time, to the air;
- panels: ``open_fraction * panel_conductance_w_k * (T_supply - T_air)`` (negative when
  cooling), ``panel_to_air_fraction`` to the air; ``T_supply`` is ``supply_cooling_c`` or
  ``supply_heating_c`` by the supply mode.

Explicit Euler with ``substeps`` per minute (:class:`RoomParameters` refuses fewer than
stability needs); every flow is booked in the :class:`EnergyLedger`, so ``stored change = panel +
solar + internal - to_outside - to_neighbor`` holds to rounding. The supply mode is ``mode``, or
with ``"auto"`` the ambient running-mean change-over of :mod:`models.room.changeover`, its mean
started at the first step's ambient temperature and its mode at the calendar's season.
"""

from __future__ import annotations

import json
import logging
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, NamedTuple, Protocol
from zoneinfo import ZoneInfo

from models.errors import ConfigError
from models.files import MAX_PARAMETER_BYTES, FileTooLarge, read_bounded
from models.room.changeover import (
    calendar_mode,
    mode_for_mean,
    parse_month_day,
    running_mean_c,
)

log = logging.getLogger(__name__)

SupplyMode = Literal["cooling", "heating"]
RoomMode = Literal["cooling", "heating", "auto"]

STEP_S = 60
"""The room's step: one minute, so that pulse-width modulation is resolved."""


def _p(default: float, lo: float, hi: float, unit: str) -> Any:
    return field(default=default, metadata={"range": (lo, hi), "unit": unit})


@dataclass(frozen=True)
class RoomParameters:
    """Physical parameters of the room; defaults reproduce UMAR's orders of magnitude.

    Every numeric field has a documented unit and a plausible range (checked on construction,
    :class:`~models.errors.ConfigError` naming the key otherwise); see ``deploy/room-umar.toml``.
    """

    air_capacity_j_k: float = _p(2.0e5, 1e3, 1e8, "J/K")
    mass_capacity_j_k: float = _p(2.5e6, 1e4, 1e9, "J/K")
    air_to_outside_w_k: float = _p(13.0, 0.0, 1e4, "W/K")
    air_to_mass_w_k: float = _p(138.0, 0.0, 1e4, "W/K")
    mass_to_outside_w_k: float = _p(1.0, 0.0, 1e4, "W/K")
    air_to_neighbor_w_k: float = _p(40.0, 0.0, 1e4, "W/K")
    solar_aperture_m2: float = _p(0.6, 0.0, 100.0, "m2")
    solar_to_air_fraction: float = _p(0.5, 0.0, 1.0, "share")
    internal_gain_w: float = _p(80.0, 0.0, 1e4, "W")
    occupied_extra_gain_w: float = _p(80.0, 0.0, 1e4, "W")
    occupied_start_h: float = _p(22.0, 0.0, 24.0, "h local")
    occupied_end_h: float = _p(7.0, 0.0, 24.0, "h local")
    panel_conductance_w_k: float = _p(80.0, 0.0, 1e4, "W/K")
    panel_to_air_fraction: float = _p(0.4, 0.0, 1.0, "share")
    supply_cooling_c: float = _p(18.0, 5.0, 25.0, "C")
    supply_heating_c: float = _p(38.0, 25.0, 70.0, "C")
    neighbor_capacity_j_k: float = _p(6.0e6, 1e4, 1e10, "J/K")
    neighbor_to_outside_w_k: float = _p(30.0, 0.0, 1e4, "W/K")
    neighbor_solar_aperture_m2: float = _p(0.8, 0.0, 100.0, "m2")
    neighbor_internal_gain_w: float = _p(120.0, 0.0, 1e4, "W")
    neighbor_setpoint_cooling_c: float = _p(24.0, 10.0, 35.0, "C")
    neighbor_setpoint_heating_c: float = _p(21.5, 10.0, 35.0, "C")
    neighbor_conditioning_w_k: float = _p(400.0, 0.0, 1e5, "W/K")
    neighbor_max_power_w: float = _p(2000.0, 0.0, 1e6, "W")
    initial_temperature_c: float = _p(23.0, 0.0, 40.0, "C")
    substeps: int = _p(4, 1, 600, "per minute")
    mode: RoomMode = "auto"
    changeover_cooling_above_c: float = _p(15.0, -10.0, 30.0, "C")
    changeover_heating_below_c: float = _p(12.0, -10.0, 30.0, "C")
    changeover_time_constant_h: float = _p(24.0, 1.0, 1000.0, "h")
    cooling_season_start: str = "05-01"
    cooling_season_end: str = "09-30"
    timezone: str = "Europe/Zurich"

    def __post_init__(self) -> None:
        for f in fields(self):
            if "range" not in f.metadata:
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"room parameter {f.name!r}: expected a number, got {value!r}")
            lo, hi = f.metadata["range"]
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ConfigError(f"room parameter {f.name!r} = {value!r} outside [{lo}, {hi}] "
                                  f"({f.metadata['unit']})")
        if int(self.substeps) != self.substeps:
            raise ConfigError(f"room parameter 'substeps' must be an integer, got {self.substeps}")
        if self.mode not in ("cooling", "heating", "auto"):
            raise ConfigError(f"room parameter 'mode' must be cooling, heating or auto, got "
                              f"{self.mode!r}")
        for key in ("cooling_season_start", "cooling_season_end"):
            parse_month_day(key, getattr(self, key))
        try:
            ZoneInfo(self.timezone)
        except Exception as exc:
            raise ConfigError(f"room parameter 'timezone': unknown zone {self.timezone!r}") from exc
        if self.changeover_heating_below_c > self.changeover_cooling_above_c:
            raise ConfigError("room parameter 'changeover_heating_below_c' must not exceed "
                              "'changeover_cooling_above_c'")
        if self.neighbor_setpoint_heating_c > self.neighbor_setpoint_cooling_c:
            raise ConfigError("room parameter 'neighbor_setpoint_heating_c' must not exceed "
                              "'neighbor_setpoint_cooling_c'")
        self._check_substeps()

    def _check_substeps(self) -> None:
        """Refuse a sub-step longer than a node's time constant (explicit Euler would diverge)."""
        dt_s = STEP_S / self.substeps
        nodes = (
            ("air", self.air_capacity_j_k, self.air_to_outside_w_k + self.air_to_mass_w_k
             + self.air_to_neighbor_w_k + self.panel_conductance_w_k),
            ("mass", self.mass_capacity_j_k, self.air_to_mass_w_k + self.mass_to_outside_w_k),
            ("neighbor", self.neighbor_capacity_j_k, self.air_to_neighbor_w_k
             + self.neighbor_to_outside_w_k + self.neighbor_conditioning_w_k),
        )
        for node, capacity_j_k, conductance_w_k in nodes:
            if dt_s * conductance_w_k > capacity_j_k:
                needed = math.ceil(STEP_S * conductance_w_k / capacity_j_k)
                raise ConfigError(
                    f"room parameter 'substeps' = {self.substeps}: a sub-step of {dt_s:g} s is "
                    f"longer than the {capacity_j_k / conductance_w_k:.3g} s time constant of the "
                    f"{node} node, so explicit Euler diverges; need substeps >= {needed}"
                )

    @classmethod
    def from_mapping(cls, data: dict[str, Any], source: str = "room parameters") -> RoomParameters:
        """Parameters from a flat mapping; unknown keys raise ConfigError naming them."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"{source}: unknown key(s) {unknown}; known keys: {sorted(known)}")
        values: dict[str, Any] = {}
        for key, value in data.items():
            default = known[key].default
            if isinstance(default, str) and not isinstance(value, str):
                raise ConfigError(f"{source}: key {key!r} expects a string, got {value!r}")
            if isinstance(default, int | float) and isinstance(value, str):
                raise ConfigError(f"{source}: key {key!r} expects a number, got {value!r}")
            values[key] = value
        try:
            return cls(**values)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_file(cls, path: str | Path) -> RoomParameters:
        """Parameters from a TOML or JSON file of flat keys (the names of this class)."""
        path = Path(path)
        try:
            text = read_bounded(path, MAX_PARAMETER_BYTES).decode("utf-8")
        except OSError as exc:
            raise ConfigError(f"room file {path}: cannot read: {exc.strerror}") from exc
        except (FileTooLarge, UnicodeDecodeError) as exc:
            raise ConfigError(f"room file {path}: cannot read: {exc}") from None
        try:
            if path.suffix.lower() == ".toml":
                data = tomllib.loads(text)
            elif path.suffix.lower() == ".json":
                data = json.loads(text)
            else:
                raise ConfigError(f"room file {path}: expected a .toml or .json file")
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"room file {path}: not valid {path.suffix[1:].upper()}: "
                              f"{exc}") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"room file {path}: expected a table of keys")
        return cls.from_mapping(data, source=f"room file {path}")

    def to_dict(self) -> dict[str, Any]:
        """The parameters as a flat dictionary (TOML or JSON serialisable)."""
        return asdict(self)

    def full_panel_power_w(self, room_temperature_c: float, supply_mode: SupplyMode) -> float:
        """Panel power in W with the valve fully open (negative when cooling)."""
        supply = self.supply_cooling_c if supply_mode == "cooling" else self.supply_heating_c
        return self.panel_conductance_w_k * (supply - room_temperature_c)


class WeatherSample(NamedTuple):
    """The weather during one minute: ambient temperature in C, global horizontal W/m2."""

    ambient_temperature_c: float
    solar_irradiance_w_m2: float


@dataclass(frozen=True, slots=True)
class RoomMeasurement:
    """What the room's meters show after one step; ``time_s`` is the end of the minute (UTC s)."""

    time_s: int
    room_temperature_c: float
    neighbor_temperature_c: float
    ambient_temperature_c: float
    solar_irradiance_w_m2: float
    heat_energy_kwh: float
    """Heat delivered by the panels in the minute, kWh, negative when cooling."""
    supply_mode: SupplyMode
    valve_open_fraction: float


@dataclass(frozen=True)
class RoomState:
    """Node temperatures in C, and the change-over's running mean and mode (None: not started)."""

    air_c: float
    mass_c: float
    neighbor_c: float
    ambient_mean_c: float | None = None
    supply_mode: SupplyMode | None = None

    @classmethod
    def uniform(cls, temperature_c: float) -> RoomState:
        return cls(temperature_c, temperature_c, temperature_c)


@dataclass(frozen=True)
class EnergyLedger:
    """Heat booked since the room was built, J; the bedroom's (air + mass) balance."""

    panel_j: float = 0.0
    solar_j: float = 0.0
    internal_j: float = 0.0
    to_outside_j: float = 0.0
    to_neighbor_j: float = 0.0

    @property
    def net_in_j(self) -> float:
        """Heat in minus heat lost: equals the change of stored energy."""
        return (self.panel_j + self.solar_j + self.internal_j - self.to_outside_j
                - self.to_neighbor_j)


class SolarGainModifier(Protocol):
    """Something that changes the solar gains, e.g. blinds opened by wind."""

    def solar_gain_factor(self, time_s: int) -> float:
        """Multiplier of the solar gains during the minute starting at ``time_s``."""
        ...


class _LocalTime:
    """Local hour and month-day of UTC epoch seconds, the UTC offset looked up once an hour."""

    def __init__(self, timezone: str) -> None:
        self._zone = ZoneInfo(timezone)
        self._hour_key = -(1 << 62)
        self._offset_s = 0.0
        self._date_key = -(1 << 62)
        self._month_day = (1, 1)

    def offset_s(self, time_s: float) -> float:
        key = int(time_s // 3600)
        if key != self._hour_key:
            stamp = datetime.fromtimestamp(key * 3600, tz=UTC).astimezone(self._zone)
            offset = stamp.utcoffset()
            self._offset_s = 0.0 if offset is None else offset.total_seconds()
            self._hour_key = key
        return self._offset_s

    def hour(self, time_s: float) -> float:
        return ((time_s + self.offset_s(time_s)) % 86400.0) / 3600.0

    def month_day(self, time_s: float) -> tuple[int, int]:
        local_s = time_s + self.offset_s(time_s)
        key = int(local_s // 86400)
        if key != self._date_key:
            stamp = datetime.fromtimestamp(key * 86400, tz=UTC)
            self._month_day = (stamp.month, stamp.day)
            self._date_key = key
        return self._month_day


class Room:
    """The simulated bedroom. ``step`` advances it by one minute and returns the meters' values.

    params : the room
    initial : node temperatures at the start (default: all at ``params.initial_temperature_c``)
    blinds : disturbance of the solar gains, e.g. blinds opened by wind (default: factor 1)
    """

    step_s = STEP_S

    def __init__(
        self,
        params: RoomParameters | None = None,
        *,
        initial: RoomState | None = None,
        blinds: SolarGainModifier | None = None,
    ) -> None:
        self.params = params or RoomParameters()
        start = initial or RoomState.uniform(self.params.initial_temperature_c)
        self._air_c = float(start.air_c)
        self._mass_c = float(start.mass_c)
        self._neighbor_c = float(start.neighbor_c)
        self._ambient_mean_c = start.ambient_mean_c
        self._mode: SupplyMode | None = start.supply_mode
        self._blinds = blinds
        self._local = _LocalTime(self.params.timezone)
        self._season = (parse_month_day("cooling_season_start", self.params.cooling_season_start),
                        parse_month_day("cooling_season_end", self.params.cooling_season_end))
        self._ledger = [0.0, 0.0, 0.0, 0.0, 0.0]

    @property
    def state(self) -> RoomState:
        return RoomState(self._air_c, self._mass_c, self._neighbor_c, self._ambient_mean_c,
                         self._mode)

    @property
    def ledger(self) -> EnergyLedger:
        return EnergyLedger(*self._ledger)

    def stored_energy_j(self) -> float:
        """C_air T_air + C_mass T_mass in J (relative to 0 C): the bedroom's stored heat."""
        p = self.params
        return p.air_capacity_j_k * self._air_c + p.mass_capacity_j_k * self._mass_c

    def supply_mode_at(self, time_s: float) -> SupplyMode:
        """The supply mode (cooling or heating) of the step starting at ``time_s``."""
        mode = self.params.mode
        if mode != "auto":
            return mode
        if self._mode is not None:
            return self._mode
        return self._calendar_mode(time_s)

    def _calendar_mode(self, time_s: float) -> SupplyMode:
        return calendar_mode(self._local.month_day(time_s), *self._season)

    def occupied(self, time_s: float) -> bool:
        """Whether the bedroom is occupied at ``time_s`` (local-time profile)."""
        p = self.params
        hour = self._local.hour(time_s)
        if p.occupied_start_h <= p.occupied_end_h:
            return p.occupied_start_h <= hour < p.occupied_end_h
        return hour >= p.occupied_start_h or hour < p.occupied_end_h

    def step(
        self, valve_open_fraction: float, weather: WeatherSample, time_s: int
    ) -> RoomMeasurement:
        """Advance one minute from ``time_s`` (UTC epoch seconds, a whole minute).

        valve_open_fraction : share of the minute the panel valve is open, in [0, 1]
        weather : ambient temperature (C) and global horizontal irradiance (W/m2) during the minute
        """
        f = float(valve_open_fraction)
        if not 0.0 <= f <= 1.0:  # also refuses NaN
            raise ValueError(
                f"room: valve_open_fraction must be in [0, 1], got {valve_open_fraction}"
            )
        if time_s % STEP_S:
            raise ValueError(f"room: time_s must be a whole minute, got {time_s}")
        p = self.params
        t_amb = float(weather.ambient_temperature_c)
        ghi = float(weather.solar_irradiance_w_m2)
        mode = self.supply_mode_at(time_s)
        if self.params.mode == "auto":
            self._change_over(mode, t_amb)
        factor = 1.0 if self._blinds is None else self._blinds.solar_gain_factor(time_s)
        solar_w = p.solar_aperture_m2 * ghi * factor
        solar_air_w = p.solar_to_air_fraction * solar_w
        solar_mass_w = solar_w - solar_air_w
        internal_w = p.internal_gain_w + (p.occupied_extra_gain_w if self.occupied(time_s) else 0.0)
        if mode == "cooling":
            supply_c = p.supply_cooling_c
            n_set = p.neighbor_setpoint_cooling_c
            n_sign = -1.0
        else:
            supply_c = p.supply_heating_c
            n_set = p.neighbor_setpoint_heating_c
            n_sign = 1.0
        n_gain_w = p.neighbor_solar_aperture_m2 * ghi * factor + p.neighbor_internal_gain_w
        kp = f * p.panel_conductance_w_k
        to_air = p.panel_to_air_fraction
        ua_ao, ua_am, ua_mo = p.air_to_outside_w_k, p.air_to_mass_w_k, p.mass_to_outside_w_k
        ua_an, ua_no = p.air_to_neighbor_w_k, p.neighbor_to_outside_w_k
        n_k, n_max = p.neighbor_conditioning_w_k, p.neighbor_max_power_w
        dt = STEP_S / p.substeps
        ka, km, kn = dt / p.air_capacity_j_k, dt / p.mass_capacity_j_k, dt / p.neighbor_capacity_j_k
        air, mass, nb = self._air_c, self._mass_c, self._neighbor_c
        panel_j = outside_j = neighbor_j = 0.0
        for _ in range(p.substeps):
            q_ao = ua_ao * (t_amb - air)
            q_mo = ua_mo * (t_amb - mass)
            q_am = ua_am * (mass - air)
            q_an = ua_an * (nb - air)
            panel = kp * (supply_c - air)
            panel_air = to_air * panel
            # the living room's own panels: proportional towards its setpoint, one direction only
            demand = n_k * (nb - n_set) * -n_sign
            conditioning = n_sign * min(n_max, demand) if demand > 0.0 else 0.0
            air += (q_ao + q_am + q_an + solar_air_w + internal_w + panel_air) * ka
            mass += (q_mo - q_am + solar_mass_w + panel - panel_air) * km
            nb += (ua_no * (t_amb - nb) - q_an + n_gain_w + conditioning) * kn
            panel_j += panel * dt
            outside_j -= (q_ao + q_mo) * dt
            neighbor_j -= q_an * dt
        self._air_c, self._mass_c, self._neighbor_c = air, mass, nb
        ledger = self._ledger
        ledger[0] += panel_j
        ledger[1] += solar_w * STEP_S
        ledger[2] += internal_w * STEP_S
        ledger[3] += outside_j
        ledger[4] += neighbor_j
        return RoomMeasurement(time_s + STEP_S, air, nb, t_amb, ghi, panel_j / 3.6e6, mode, f)

    def _change_over(self, mode: SupplyMode, ambient_c: float) -> None:
        """Update the running mean with this step's ambient temperature; set the next mode."""
        p = self.params
        mean = running_mean_c(self._ambient_mean_c, ambient_c, STEP_S, p.changeover_time_constant_h)
        self._ambient_mean_c = mean
        self._mode = mode_for_mean(mean, mode, p.changeover_cooling_above_c,
                                   p.changeover_heating_below_c) or mode
