"""The comfort watchdog: the thermostat takes over from an MPC that lets the room leave the band
while it holds back capacity.

The charge of one MPC cycle, decided at grid instant t for (t, t + 20 min], is the room
temperature measured at t + 20 min against the occupants' band there (not the MPC's narrowed
band), on the side the supply acts on, times the 20 minutes, in K h: in heating, the room below
the band with a duty under :data:`FULL_DUTY`, or above it with a duty over :data:`CLOSED_DUTY`;
cooling mirrors it. Cycles at full capacity and cycles the thermostat decided are not charged.
Once the charge over the last :data:`WINDOW_S` reaches the budget, the thermostat keeps the room
until no charged cycle is left in the window (24 hours after the instant that judged the last
one); then the MPC decides again. There is no state of its own: the charge and the hold are
derived each cycle from the recorded decisions, reasons and measured grid, so they survive a
restart. Why this rule: docs/decisions.md.

Limits: the end-of-interval sample stands for the whole interval; a cycle whose interval the
thermostat took over within (a stale signal, an override) is still charged to the MPC; a store
unreadable at start-up gives a clean slate; a retention under about a day forgets the charge.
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
