"""Disturbances of the simulated room: what the paper's experiments met.

Blinds opened by wind (solar gains ``blinds_gain_factor`` times higher for hours), lost connection
to the actuators, sensor noise, dropouts (empty fields in the table, missing messages over MQTT)
and stuck sensors (the last value repeated for hours). Each is off by default and has its own
random stream, ``numpy.random.default_rng([seed, stream])``, so the same seed gives the same
events. Both the data generator and the live MQTT device use them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from models.errors import ConfigError
from models.signals import SENSOR_NAMES
from models.timebase import format_utc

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


class UniformStream:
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
                 draws: UniformStream) -> None:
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
    """Blinds and connection events in simulated time; a :class:`~plant.SolarGainModifier`.

    Ask in non-decreasing time; every minute is drawn once, whatever the order of the questions.
    """

    def __init__(self, config: Disturbances, seed: int) -> None:
        self.config = config
        self._blinds = _EventProcess(config.blinds, config.blinds_per_day,
                                     config.blinds_duration_h, UniformStream(seed, 10))
        self._connection = _EventProcess(config.connection_loss, config.connection_loss_per_day,
                                         config.connection_loss_duration_h, UniformStream(seed, 11))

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
        self._draws = {name: UniformStream(seed, 30 + i) for i, name in enumerate(names)}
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
