"""The comfort watchdog: the thermostat takes over from an MPC that lets the room leave the band
while it holds back capacity.

A model can pass every check at load time and still fail in closed loop on a room it was not
trained for: on a very heavy room in heating, the population benchmark's PICNN-MPC planned almost
no heat while the room sat below the band, 23.7 K h in five days against the thermostat's 0.2
(``benchmarks/bench_closed_loop_population.py``). The thermostat cannot fail that way: below its
band it opens the valve. So the watchdog charges the MPC with the discomfort it could have
prevented, and hands the room to the thermostat once the charge over the last 24 hours reaches a
budget.

The charge of one MPC cycle, decided at grid instant t for the interval (t, t + 20 min], is the
room temperature measured at t + 20 min against the occupants' band there (not the narrower band
the MPC plans against), on the side the supply acts on:

- heating: the room below the band while the duty was under :data:`FULL_DUTY` (heat held back),
  or above the band while the valve was open at all (heating a warm room); cooling mirrors it;
- times the 20 minutes, in K h.

Discomfort at full capacity is not charged: panels that cannot hold the band fail the thermostat
alike. Cycles the thermostat decided are not charged either. The watchdog keeps no state of its
own: the charge is summed each cycle from the recorded decisions and the measured grid, so it
survives a restart and clears itself as the charged cycles leave the window; the MPC decides
again once what is left is under the budget. An MPC that keeps failing therefore costs the room at
most about the budget per 24 hours beyond what the thermostat would have allowed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from models.control.comfort import ComfortBand
from models.timebase import BASE_PERIOD_S

#: A duty at or above this counts as full capacity (PWM rounding of a plan at its bound).
FULL_DUTY = 0.99
#: Default budget of discomfort the MPC may cause with capacity unused, K h per window.
DEFAULT_BUDGET_KH = 2.0
#: The window the charge is summed over, s.
WINDOW_S = 24 * 3600
PERIOD_H = BASE_PERIOD_S / 3600.0


@dataclass(frozen=True)
class MpcCycle:
    """One cycle the MPC decided: its grid instant (UTC epoch s), the duty it commanded in [0, 1]
    and the supply mode the duty acted in."""

    time_s: int
    duty: float
    supply_mode: Literal["cooling", "heating"]


@dataclass(frozen=True)
class ComfortWatchdog:
    """The rule of the module docstring for one room.

    band : the occupants' comfort band (what the thermostat keeps)
    budget_kh : discomfort charged to the MPC over ``window_s`` that hands the room to the
        thermostat, K h (> 0)
    """

    band: ComfortBand
    budget_kh: float = DEFAULT_BUDGET_KH
    window_s: int = WINDOW_S

    def __post_init__(self) -> None:
        if not (math.isfinite(self.budget_kh) and self.budget_kh > 0):
            raise ValueError(f"comfort watchdog: budget must be > 0 K h, got {self.budget_kh!r}")
        if self.window_s < BASE_PERIOD_S:
            raise ValueError(f"comfort watchdog: window must be >= {BASE_PERIOD_S} s")

    def charge_kh(self, now_s: int, cycles: Iterable[MpcCycle],
                  room_temperature_c: dict[int, float]) -> float:
        """Discomfort charged to the MPC over the window ending at ``now_s``, K h.

        cycles : the MPC's cycles (any order; those outside the window are ignored)
        room_temperature_c : measured room temperature by grid instant, C (NaN or absent:
            the cycle is not judged)
        """
        total_k = 0.0  # K times periods: one rounding at the end
        for c in cycles:
            end = c.time_s + BASE_PERIOD_S
            if not (now_s - self.window_s < end <= now_s):
                continue
            room = room_temperature_c.get(end, math.nan)
            if not math.isfinite(room):
                continue
            lower, upper = (float(b[0]) for b in self.band.bounds(np.array([end])))
            below, above = max(0.0, lower - room), max(0.0, room - upper)
            pushes_toward, pushes_away = (below, above) if c.supply_mode == "heating" else (
                above, below)
            held_back = c.duty < FULL_DUTY
            total_k += pushes_toward * held_back + pushes_away * (c.duty > 0.0)
        return total_k * PERIOD_H

    def verdict(self, now_s: int, cycles: Iterable[MpcCycle],
                room_temperature_c: dict[int, float]) -> str | None:
        """None while the charge is under the budget, else the fallback reason."""
        charge = self.charge_kh(now_s, cycles, room_temperature_c)
        if charge < self.budget_kh - 1e-9:  # six periods 1 K off reach a 2 K h budget
            return None
        return (f"comfort watchdog: the MPC let the room leave the band by {charge:.1f} K h in "
                f"the last {self.window_s / 3600:.0f} h with capacity unused (budget "
                f"{self.budget_kh:.1f} K h)")
