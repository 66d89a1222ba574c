"""The central change-over between cooling and heating supply: the ambient running-mean rule.

The supply follows a first-order running mean of the ambient temperature (time constant
``time_constant_h``): cooling when the mean rises above ``cooling_above_c``, heating when it falls
below ``heating_below_c``, unchanged in between. The simulated room uses this rule for its supply,
and the controller uses the same rule for a room whose gateway publishes no supply mode.

Until the mean has run for one time constant (a controller just started, with no recorded
history to feed it), and while it has not left the band between the thresholds, the season of
the calendar decides (:func:`calendar_mode`): one cool July morning must not lock a room into
heating.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime
from typing import Literal

from models.errors import ConfigError

SupplyMode = Literal["cooling", "heating"]


def running_mean_c(mean_c: float | None, ambient_c: float, dt_s: float,
                   time_constant_h: float) -> float:
    """The running mean after ``dt_s`` seconds at ``ambient_c`` (explicit first-order filter).

    The first value (``mean_c`` None) starts the mean; a step longer than the time constant is
    clamped to it, so the mean never overshoots.
    """
    if mean_c is None:
        return ambient_c
    gain = min(1.0, dt_s / (3600.0 * time_constant_h))
    return mean_c + (ambient_c - mean_c) * gain


def mode_for_mean(mean_c: float, mode: SupplyMode | None, cooling_above_c: float,
                  heating_below_c: float) -> SupplyMode | None:
    """The supply mode for a running mean; ``mode`` (possibly None: unknown) in between."""
    if mean_c > cooling_above_c:
        return "cooling"
    if mean_c < heating_below_c:
        return "heating"
    return mode


@dataclass
class Changeover:
    """The rule as an object that is fed ambient readings in time order (the controller's use).

    ``mode`` is None until the mean has left the band between the two thresholds once.
    """

    cooling_above_c: float = 15.0
    heating_below_c: float = 12.0
    time_constant_h: float = 24.0
    mean_c: float | None = None
    mode: SupplyMode | None = None
    last_time_s: float | None = None
    first_time_s: float | None = None

    def __post_init__(self) -> None:
        if not (self.heating_below_c <= self.cooling_above_c and self.time_constant_h > 0):
            raise ConfigError("changeover: need heating_below_c <= cooling_above_c and a "
                              f"positive time constant, got {self.heating_below_c}, "
                              f"{self.cooling_above_c}, {self.time_constant_h}")

    def settled(self, time_s: float) -> bool:
        """Whether the mean has run for at least one time constant by ``time_s``."""
        return (self.first_time_s is not None
                and time_s - self.first_time_s >= 3600.0 * self.time_constant_h)

    def update(self, ambient_c: float, time_s: float) -> SupplyMode | None:
        """Feed one ambient reading (C) at ``time_s``; readings not after the last are ignored."""
        if not math.isfinite(ambient_c):
            return self.mode
        if self.last_time_s is not None and time_s <= self.last_time_s:
            return self.mode
        if self.first_time_s is None:
            self.first_time_s = time_s
        dt_s = 0.0 if self.last_time_s is None else time_s - self.last_time_s
        self.mean_c = running_mean_c(self.mean_c, ambient_c, dt_s, self.time_constant_h)
        self.last_time_s = time_s
        self.mode = mode_for_mean(self.mean_c, self.mode, self.cooling_above_c,
                                  self.heating_below_c)
        return self.mode


def calendar_mode(month_day: tuple[int, int], first: tuple[int, int],
                  last: tuple[int, int]) -> SupplyMode:
    """Cooling from ``first`` to ``last`` (month, day; inclusive, wrapping the new year where
    ``first`` is later), heating otherwise."""
    if first <= last:
        return "cooling" if first <= month_day <= last else "heating"
    return "cooling" if (month_day >= first or month_day <= last) else "heating"


def parse_month_day(key: str, text: str) -> tuple[int, int]:
    """(month, day) of ``'MM-DD'``; ConfigError naming ``key`` otherwise."""
    try:
        month, day = (int(x) for x in text.split("-"))
        datetime(2001, month, day)
    except (ValueError, AttributeError) as exc:
        raise ConfigError(f"{key!r}: expected 'MM-DD', got {text!r}") from exc
    return month, day
