"""The valve: the duty-cycle rule and pulse-width modulation, in one place.

Duty rule: the first planned heat ``u_0`` (kWh per 20-minute period) becomes the duty cycle
``u_0 / u_min`` in cooling (``u_min = -max_heat_kwh``) and ``u_0 / u_max`` in heating, clipped
to [0, 1]; anything not finite gives 0 (closed), never an open valve.

Pulse-width modulation: periods are aligned to multiples of ``period_s`` in UTC epoch time (for
1200 s: :00, :20 and :40 of every hour), and the valve is open for the first ``duty * period_s``
seconds of every period. A new duty applies at once to the rest of the current period. A duty
below 0 counts as 0 and one above 1 as 1; a NaN duty is refused (ValueError), never read as open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from models.errors import ConfigError
from models.timebase import BASE_PERIOD_S

#: Pulse-width period of the MPC's valve commands unless a room sets ``pwm_period_s``, s.
DEFAULT_PWM_PERIOD_S = BASE_PERIOD_S


def duty_from_heat(
    u0_kwh: float, mode: Literal["cooling", "heating"], max_heat_kwh: float
) -> float:
    """Valve duty cycle in [0, 1] for a first planned heat ``u0_kwh`` (kWh per base period).

    ``max_heat_kwh`` (> 0) is the panels' capacity per base period; a non-finite input gives 0.
    """
    if not (math.isfinite(u0_kwh) and math.isfinite(max_heat_kwh) and max_heat_kwh > 0):
        return 0.0
    duty = -u0_kwh / max_heat_kwh if mode == "cooling" else u0_kwh / max_heat_kwh
    return min(1.0, max(0.0, duty))


@dataclass(frozen=True)
class ValveCommand:
    """A pulse-width command as the gateway holds it: duty in [0, 1], period and expiry (UTC s)."""

    duty: float
    period_s: int = BASE_PERIOD_S
    valid_until_s: float = math.inf

    def __post_init__(self) -> None:
        if not (isinstance(self.duty, int | float) and 0.0 <= self.duty <= 1.0):
            raise ConfigError(f"valve command: duty must be a number in [0, 1], got {self.duty!r}")
        if not (isinstance(self.period_s, int) and 60 <= self.period_s <= 86400):
            raise ConfigError(f"valve command: period_s must be an integer in [60, 86400], "
                              f"got {self.period_s!r}")
        if math.isnan(self.valid_until_s):
            raise ConfigError("valve command: valid_until_s is NaN")

    def valid_at(self, time_s: float) -> bool:
        return time_s < self.valid_until_s

    def open_fraction(self, start_s: float, end_s: float) -> float:
        """Share of [start_s, end_s) with the valve open (see :func:`pwm_open_fraction`)."""
        return pwm_open_fraction(self.duty, self.period_s, start_s, end_s)


def pwm_open_fraction(duty: float, period_s: int, start_s: float, end_s: float) -> float:
    """Share of [start_s, end_s) during which a pulse-width-modulated valve is open.

    Periods start at multiples of ``period_s`` (UTC epoch seconds); in each the valve is open
    during [p, p + duty * period_s), exactly for any interval. A duty below 0 counts as 0, above
    1 as 1. Raises ValueError for a NaN duty, a period that is not positive and finite, or an
    empty or non-finite interval.
    """
    if math.isnan(duty):
        raise ValueError("pwm: duty is NaN")
    if not (math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"pwm: period_s must be positive and finite, got {period_s!r}")
    if not (math.isfinite(start_s) and math.isfinite(end_s) and end_s > start_s):
        raise ValueError(f"pwm: empty interval [{start_s}, {end_s})")
    if duty <= 0.0:
        return 0.0
    if duty >= 1.0:
        return 1.0
    on_s = duty * period_s
    p = math.floor(start_s / period_s) * period_s
    open_s = 0.0
    while p < end_s:
        lo = max(start_s, p)
        hi = min(end_s, p + on_s)
        if hi > lo:
            open_s += hi - lo
        p += period_s
    return open_s / (end_s - start_s)
