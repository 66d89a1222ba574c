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
  or above the band while the valve was open (a duty over :data:`CLOSED_DUTY`: heating a warm
  room); cooling mirrors it;
- times the 20 minutes, in K h.

Discomfort at full capacity is not charged: panels that cannot hold the band fail the thermostat
alike. Cycles the thermostat decided are not charged either.

Once the charge reaches the budget the thermostat keeps the room until no charged cycle is left
in the window, that is until 24 hours after the instant that judged the MPC's last charged cycle
(released as soon as the charge falls under the budget instead, a slowly failing MPC flapped: on
the heavy room above it decided a few cycles at a time between fallbacks, 8.5 K h in the five
days). Then the MPC decides
again with a clean slate, and an MPC that keeps failing costs the room about the budget per
retry, one retry a day at most. The watchdog keeps no state of its own: the charge is summed each
cycle from the recorded decisions and the measured grid, and whether it holds the room from the
recorded reasons, so both survive a restart.

Limits: the end-of-interval sample stands for the whole interval; a cycle whose interval the
thermostat took over within (a signal gone stale, an override) is still charged to the MPC; a
store that cannot be read at start-up starts the watchdog with a clean slate (the status shows
the store error); and a store retention under about a day forgets charged cycles.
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
#: A duty at or below this counts as a closed valve (an interior-point solver's zero is 1e-9).
CLOSED_DUTY = 0.01
#: Default budget of discomfort the MPC may cause with capacity unused, K h per window.
DEFAULT_BUDGET_KH = 2.0
#: The window the charge is summed over, s.
WINDOW_S = 24 * 3600
#: How the watchdog's fallback reasons begin (how a restarted controller knows it holds a room).
REASON_PREFIX = "comfort watchdog"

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
    budget_kh : discomfort charged to the MPC over :data:`WINDOW_S` that hands the room to the
        thermostat, K h (> 0)
    """

    band: ComfortBand
    budget_kh: float = DEFAULT_BUDGET_KH

    def __post_init__(self) -> None:
        if not (math.isfinite(self.budget_kh) and self.budget_kh > 0):
            raise ValueError(f"comfort watchdog: budget must be > 0 K h, got {self.budget_kh!r}")

    def charge_kh(self, now_s: int, cycles: Iterable[MpcCycle],
                  room_temperature_c: dict[int, float]) -> float:
        """Discomfort charged to the MPC over the window ending at ``now_s``, K h.

        cycles : the MPC's cycles (any order; those outside the window are ignored)
        room_temperature_c : measured room temperature by grid instant, C (NaN or absent:
            the cycle is not judged)
        """
        judged = [(c, room_temperature_c.get(c.time_s + BASE_PERIOD_S, math.nan))
                  for c in cycles if now_s - WINDOW_S < c.time_s + BASE_PERIOD_S <= now_s]
        judged = [(c, room) for c, room in judged if math.isfinite(room)]
        if not judged:
            return 0.0
        room = np.array([r for _, r in judged])
        lower, upper = self.band.bounds(np.array([c.time_s + BASE_PERIOD_S for c, _ in judged]))
        below, above = np.maximum(0.0, lower - room), np.maximum(0.0, room - upper)
        heating = np.array([c.supply_mode == "heating" for c, _ in judged])
        duty = np.array([c.duty for c, _ in judged])
        toward, away = np.where(heating, below, above), np.where(heating, above, below)
        total_k = np.sum(toward * (duty < FULL_DUTY) + away * (duty > CLOSED_DUTY))  # K periods
        return float(total_k) * PERIOD_H

    def verdict(self, now_s: int, cycles: Iterable[MpcCycle],
                room_temperature_c: dict[int, float], holding: bool = False) -> str | None:
        """None if the MPC may decide, else the fallback reason.

        holding : the watchdog decided the room's latest cycle that either it or the MPC decided
            (it holds the room until no charged cycle is left in the window)
        """
        charge = self.charge_kh(now_s, cycles, room_temperature_c)
        hours = f"{WINDOW_S / 3600:.0f} h"
        if holding and charge > 0.0:
            return (f"{REASON_PREFIX}: the thermostat keeps the room until the MPC's cycles that "
                    f"left it outside the band have left the last {hours} ({charge:.2f} K h "
                    "left)")
        if charge < self.budget_kh - 1e-9:  # six periods 1 K off reach a 2 K h budget
            return None
        return (f"{REASON_PREFIX}: the MPC let the room leave the band by {charge:.1f} K h in the "
                f"last {hours} with capacity unused (budget {self.budget_kh:.1f} K h)")
