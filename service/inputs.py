"""What a room's gateway and weather source told the controller: checked readings, their ages,
and their accumulation onto the 20-minute grid.

A parsed reading (:mod:`service.topics`) is accepted unless its timestamp is older than the
sensor's maximum age (``stale``), ahead beyond a tolerance (``future``), the last accepted one's
again (``duplicate``) or older than it (``out_of_order``): :data:`ACCEPTANCE_REASONS`, counted
and logged by the caller. The grid row at ``t`` holds the latest temperatures at or before ``t``
within their maximum age, the mean irradiance and the summed heat energy of the readings stamped
in ``(t - 20 min, t]``.

A sensor's maximum age is either configured, or learned from its traffic: twice the median
interval between its recent accepted readings, that interval taken within
:data:`LEARNED_INTERVAL_RANGE_S` (the lower end until two readings have come).
"""

from __future__ import annotations

import itertools
import math
import statistics
import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from models.signals import SENSOR_NAMES
from models.timebase import BASE_PERIOD_S
from models.weather.forecast import WeatherForecast
from service.store import GridRow
from service.topics import SupplyMode, WeatherForecastPayload

INSTANT_SENSORS = ("room_temperature", "neighbor_temperature", "ambient_temperature")
INTERVAL_SENSORS = ("solar_irradiance", "heat_energy")
#: signals the MPC cannot run without
REQUIRED_SENSORS = ("room_temperature", "neighbor_temperature", "ambient_temperature",
                    "solar_irradiance")
#: why a parsed reading or forecast was refused: label values of the rejection counters
AcceptanceReason = Literal["future", "stale", "duplicate", "out_of_order", "not_finite",
                           "irregular"]
ACCEPTANCE_REASONS: tuple[str, ...] = get_args(AcceptanceReason)
#: the interval a learned maximum age assumes: at least the contract's minute, at most half a
#: control period (a reading is then at most one period old when used), s
LEARNED_INTERVAL_RANGE_S = (60.0, BASE_PERIOD_S / 2)
#: a reading is stale after this many of its sensor's intervals
STALE_AFTER_INTERVALS = 2.0


@dataclass(frozen=True)
class Reading:
    value: float
    ts_s: float
    received_s: float


@dataclass(frozen=True)
class ForecastReading:
    forecast: WeatherForecast
    received_s: float


class RoomInputs:
    """The latest checked inputs of one room; thread-safe (MQTT thread writes, cycles read).

    max_age_s : maximum age of each sensor's reading, s (simulated time); None: learned from the
        sensor's traffic (module docstring)
    forecast_max_age_s : a forecast received longer ago than this is not used
    future_tolerance_s : how far ahead of the controller's clock a timestamp may be, s
    """

    def __init__(self, max_age_s: Mapping[str, float | None], forecast_max_age_s: float,
                 future_tolerance_s: float = 60.0) -> None:
        self._configured_age_s = {name: None if max_age_s[name] is None
                                  else float(max_age_s[name])  # type: ignore[arg-type]
                                  for name in SENSOR_NAMES}
        self.forecast_max_age_s = forecast_max_age_s
        self.future_tolerance_s = future_tolerance_s
        self._lock = threading.RLock()
        self._latest: dict[str, Reading] = {}
        self._recent: dict[str, deque[Reading]] = {n: deque(maxlen=256) for n in SENSOR_NAMES}
        #: interval_s of each sensor, computed when its recent readings change
        self._interval_s: dict[str, float | None] = {n: None for n in SENSOR_NAMES}
        # what a grid row can still use: a period of interval readings, an instant reading up to
        # its maximum age, and a period more for a cycle that runs late
        longest = {n: STALE_AFTER_INTERVALS * LEARNED_INTERVAL_RANGE_S[1] if a is None else a
                   for n, a in self._configured_age_s.items()}
        self._keep_s = {n: max(BASE_PERIOD_S, longest[n]) + BASE_PERIOD_S for n in SENSOR_NAMES}
        self._forecast: ForecastReading | None = None
        self._supply: tuple[SupplyMode, float, float] | None = None

    # -- accepting -----------------------------------------------------------------------------
    def _plausible(self, ts_s: float, max_age_s: float, last_ts_s: float | None,
                   now_s: float) -> AcceptanceReason | None:
        if ts_s > now_s + self.future_tolerance_s:
            return "future"
        if ts_s < now_s - max_age_s:
            return "stale"
        if last_ts_s is not None:
            if ts_s == last_ts_s:
                return "duplicate"
            if ts_s < last_ts_s:
                return "out_of_order"
        return None

    def accept_sensor(self, name: str, value: float, ts_s: float,
                      now_s: float) -> AcceptanceReason | None:
        """Keep a parsed sensor reading; returns the rejection reason, or None if accepted."""
        if not math.isfinite(value):  # parse_sensor refuses these already
            return "not_finite"
        with self._lock:
            last = self._latest.get(name)
            why = self._plausible(ts_s, self.max_age(name), None if last is None else last.ts_s,
                                  now_s)
            if why is None:
                reading = Reading(value, ts_s, now_s)
                self._latest[name] = reading
                recent = self._recent[name]
                recent.append(reading)
                while recent[0].ts_s < ts_s - self._keep_s[name]:
                    recent.popleft()
                gaps = [b.ts_s - a.ts_s for a, b in itertools.pairwise(recent)]
                self._interval_s[name] = float(statistics.median(gaps)) if gaps else None
            return why

    def accept_forecast(self, payload: WeatherForecastPayload,
                        now_s: float) -> AcceptanceReason | None:
        times = np.array(payload.times_s(), dtype=np.float64)
        if times[-1] < now_s:
            return "stale"
        if times[0] > now_s + self.forecast_max_age_s + BASE_PERIOD_S:
            return "future"
        steps = np.diff(times)
        if times.size > 1 and not np.all(steps == steps[0]):
            return "irregular"
        step = int(steps[0]) if times.size > 1 else BASE_PERIOD_S
        if step <= 0 or step > 6 * 3600 or step % 60 or np.any(times % 60):
            return "irregular"
        forecast = WeatherForecast(times.astype(np.int64),
                                   np.array(payload.ambient_temperature, dtype=np.float64),
                                   np.array(payload.solar_irradiance, dtype=np.float64), step)
        with self._lock:
            self._forecast = ForecastReading(forecast, now_s)
        return None

    def accept_supply_mode(self, value: SupplyMode, ts_s: float,
                           now_s: float) -> AcceptanceReason | None:
        with self._lock:
            last = None if self._supply is None else self._supply[1]
            # a retained supply mode may be old: it stays valid until changed
            why = self._plausible(ts_s, math.inf, last, now_s)
            if why is None:
                self._supply = (value, ts_s, now_s)
            return why

    # -- reading ---------------------------------------------------------------------------------
    def learned(self, name: str) -> bool:
        """The sensor's maximum age follows its traffic rather than a setting."""
        return self._configured_age_s[name] is None

    def max_age(self, name: str) -> float:
        """The age beyond which the sensor's reading is stale now, s."""
        configured = self._configured_age_s[name]
        if configured is not None:
            return configured
        low, high = LEARNED_INTERVAL_RANGE_S
        interval = self.interval_s(name)
        return STALE_AFTER_INTERVALS * (low if interval is None else min(max(interval, low), high))

    @property
    def max_age_s(self) -> dict[str, float]:
        """:meth:`max_age` of every sensor, s."""
        return {name: self.max_age(name) for name in SENSOR_NAMES}

    def latest(self, name: str) -> Reading | None:
        with self._lock:
            return self._latest.get(name)

    def due(self, t_s: float) -> list[str]:
        """The instant sensors whose next reading, by their cadence, is stamped at or before
        ``t_s`` and has not come: their latest is older than ``t_s`` by at least one interval
        (less a second) and by less than two (a sensor silent longer is not waited for)."""
        out = []
        with self._lock:
            for name in INSTANT_SENSORS:
                latest = self._latest.get(name)
                interval = self.interval_s(name)
                if latest is None or interval is None:
                    continue
                if interval - 1.0 <= t_s - latest.ts_s < 2.0 * interval:
                    out.append(name)
        return out

    def readings(self, name: str, start_s: float, end_s: float) -> list[Reading]:
        """The sensor's kept readings stamped in ``[start_s, end_s]``, oldest first."""
        with self._lock:
            return [r for r in self._recent[name] if start_s <= r.ts_s <= end_s]

    def fresh_value(self, name: str, now_s: float) -> float:
        """The latest reading if it is not older than its maximum age, else NaN."""
        reading = self.latest(name)
        if reading is None or now_s - reading.ts_s > self.max_age(name):
            return math.nan
        return reading.value

    def ages(self, now_s: float) -> dict[str, float | None]:
        """Age of every sensor's latest reading, s (None: never received)."""
        with self._lock:
            return {n: (None if n not in self._latest else now_s - self._latest[n].ts_s)
                    for n in SENSOR_NAMES}

    def problems(self, now_s: float, required: tuple[str, ...] = REQUIRED_SENSORS) -> list[str]:
        """One text per required sensor that is missing or older than its maximum age."""
        out = []
        ages = self.ages(now_s)
        for name in required:
            age = ages[name]
            max_age = self.max_age(name)
            if age is None:
                out.append(f"{name} missing")
            elif age > max_age:
                text = f"{name} {age / 60:.1f} min old (max {max_age / 60:.1f} min)"
                interval = self.interval_s(name)
                if interval is not None and STALE_AFTER_INTERVALS * interval > max_age:
                    setting = (f"max_age_s.{name} = {math.ceil(STALE_AFTER_INTERVALS * interval):d}"
                               if self.learned(name) else
                               f"the room's sensor_interval_s = {math.ceil(interval):d} (or "
                               f"max_age_s.{name})")
                    text += f"; its readings come every {interval / 60:.1f} min: set {setting}"
                out.append(text)
        return out

    def interval_s(self, name: str) -> float | None:
        """The median time between the sensor's recent accepted readings, s (None with fewer
        than two)."""
        with self._lock:
            return self._interval_s[name]

    def forecast(self, now_s: float) -> WeatherForecast | None:
        with self._lock:
            f = self._forecast
        if f is None or now_s - f.received_s > self.forecast_max_age_s:
            return None
        return f.forecast

    def forecast_age_s(self, now_s: float) -> float | None:
        with self._lock:
            return None if self._forecast is None else now_s - self._forecast.received_s

    def supply_mode(self) -> SupplyMode | None:
        with self._lock:
            return None if self._supply is None else self._supply[0]

    def grid_row(self, t_s: int) -> GridRow:
        """The measurement-table row of the grid instant ``t_s`` from the readings kept."""
        with self._lock:
            values: dict[str, float] = {}
            for name in INSTANT_SENSORS:
                best = math.nan
                for r in reversed(self._recent[name]):
                    if r.ts_s <= t_s:
                        if t_s - r.ts_s <= self.max_age(name):
                            best = r.value
                        break
                values[name] = best
            for name in INTERVAL_SENSORS:
                inside = [r.value for r in self._recent[name]
                          if t_s - BASE_PERIOD_S < r.ts_s <= t_s]
                if not inside:
                    values[name] = math.nan
                elif name == "solar_irradiance":
                    values[name] = float(np.mean(inside))
                else:
                    values[name] = float(np.sum(inside))
        return GridRow(int(t_s), **values)
