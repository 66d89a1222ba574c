"""The panels' shortfall: evidence that a room's supply cannot hold its band.

A control period whose valve was open throughout (duty at least :data:`FULL_DUTY`), which began
with the room outside the band on the side the supply acts on and ended further outside, shows
the panels falling short: with all the heat (or cold) they have, the room lost ground. The MPC
saves energy by keeping a room nearer the band's edge than the thermostat does; a room its
panels can hold recovers from that, one whose panels fall short pays for every kWh held back
over the following days, in the heat its mass did not store. So for ``memory_s`` after the end
of such a period the safety floor keeps the MPC's duty at least the thermostat's
(:func:`models.control.decision.safety_floor`). Derived each cycle from the applied duties and
the measured grid, so a restart keeps it. Why: docs/decisions.md, "The floor remembers
panels that fell short".
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from models.control.comfort import ComfortBand
from models.control.watchdog import FULL_DUTY
from models.timebase import BASE_PERIOD_S

#: how long the floor keeps the thermostat's duty after a shortfall, s
DEFAULT_MEMORY_S = 48 * 3600


@dataclass(frozen=True)
class Shortfall:
    """The latest period the panels fell short: its grid instant (UTC epoch s, the period is
    ``[time_s, time_s + 1200]``) and the room temperature measured at its start and end, C."""

    time_s: int
    start_c: float
    end_c: float

    def describe(self) -> str:
        return f"the panels fell short at full duty ({self.start_c:.2f} to {self.end_c:.2f} C)"


def latest_shortfall(now_s: int, applied_duty: Mapping[int, float],
                     room_temperature_c: Mapping[int, float], band: ComfortBand,
                     supply_mode: Literal["cooling", "heating"],
                     memory_s: int = DEFAULT_MEMORY_S) -> Shortfall | None:
    """The latest shortfall (module docstring) whose period ended in ``(now_s - memory_s,
    now_s]``, or None.

    applied_duty : the duty each cycle applied, in [0, 1], by grid instant (UTC epoch s)
    room_temperature_c : measured room temperature by grid instant, C (NaN or absent: that
        period is not judged)
    supply_mode : the mode the periods are judged in (the supply's side of the band)
    """
    periods = []  # (t0, start, end) of the full-duty periods with both readings
    for t0, duty in applied_duty.items():
        t1 = t0 + BASE_PERIOD_S
        if duty < FULL_DUTY or not now_s - memory_s < t1 <= now_s:
            continue
        start = room_temperature_c.get(t0, math.nan)
        end = room_temperature_c.get(t1, math.nan)
        if math.isfinite(start) and math.isfinite(end):
            periods.append((t0, start, end))
    if not periods:
        return None
    lower, upper = band.bounds(np.array([t0 for t0, _, _ in periods], dtype=np.float64))
    found: Shortfall | None = None
    for (t0, start, end), low, high in zip(periods, lower.tolist(), upper.tolist(), strict=True):
        if supply_mode == "heating":
            short = start < low and end < start
        else:
            short = start > high and end > start
        if short and (found is None or t0 > found.time_s):
            found = Shortfall(int(t0), float(start), float(end))
    return found
