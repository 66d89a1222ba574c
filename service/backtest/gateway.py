"""The transport and the site gateway of a backtest, in memory.

:class:`MemoryGateway` is the :class:`service.controller.Publisher` of a backtest: the payload
bytes the MQTT link would carry arrive here, and the gateway's rule of the contract (that of
``sim-room``, :func:`service.topics.judge_valve_command`) decides what the valve does. A
malformed command is counted and never executed; validity ends at ``valid_until`` or the
message expiry (in simulated seconds), whichever is first; an expired, future (beyond
:data:`FUTURE_TOLERANCE_S`) or stale (``(ts, seq)`` not newer) command is refused. The held
command sets the valve by pulse-width modulation
(:meth:`models.room.valve.ValveCommand.open_fraction`); without one the loop runs the gateway's
own thermostat.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from models.room.valve import ValveCommand
from service.topics import PayloadError, Topics, judge_valve_command, parse_valve_command

#: how far ahead of the gateway's clock a command's ``ts`` may be (as sim-room at speed 1), s
FUTURE_TOLERANCE_S = 301.0


@dataclass(frozen=True)
class HeldCommand:
    """A command the gateway accepted: the valve command, its stamp, sequence number and mode."""

    command: ValveCommand
    ts_s: float
    seq: int
    mode: str
    received_s: float


@dataclass
class GatewayCounters:
    accepted: int = 0
    rejected: int = 0
    expired: int = 0
    stale: int = 0
    statuses: int = 0


@dataclass
class MemoryGateway:
    """Commands in, the valve command in force out; ``now`` is the backtest's simulated clock."""

    now: Callable[[], float]
    held: HeldCommand | None = None
    counters: GatewayCounters = field(default_factory=GatewayCounters)
    accepted: list[HeldCommand] = field(default_factory=list)
    last_status: bytes | None = None

    # -- the Publisher protocol ------------------------------------------------------------
    def publish_command(self, topics: Topics, payload: bytes, expiry_s: int) -> bool:
        """Deliver a command (always 'queued': the in-memory transport never loses one)."""
        now = self.now()
        try:
            command = parse_valve_command(payload)
        except PayloadError:
            self.counters.rejected += 1
            return True
        held = None if self.held is None else (self.held.ts_s, self.held.seq)
        verdict, ts_s, valid_until_s = judge_valve_command(command, now, held, expiry_s,
                                                           FUTURE_TOLERANCE_S)
        if verdict == "expired":
            self.counters.expired += 1
        elif verdict == "future":
            self.counters.rejected += 1
        elif verdict == "stale":
            self.counters.stale += 1
        else:
            valve = ValveCommand(float(command.duty), command.period_s, valid_until_s)
            self.held = HeldCommand(valve, ts_s, command.seq, command.mode, now)
            self.accepted.append(self.held)
            self.counters.accepted += 1
        return True

    def publish_status(self, topics: Topics, payload: bytes) -> None:
        self.last_status = payload
        self.counters.statuses += 1

    # -- the valve -------------------------------------------------------------------------
    def command_at(self, time_s: float) -> HeldCommand | None:
        """The command in force during the minute starting at ``time_s``, or None."""
        held = self.held
        if held is None or not held.command.valid_at(time_s):
            return None
        return held

    def open_fraction(self, time_s: float, end_s: float) -> float | None:
        """Open share of [time_s, end_s) under the command in force; None without one."""
        held = self.command_at(time_s)
        if held is None:
            return None
        fraction = held.command.open_fraction(time_s, end_s)
        return fraction if math.isfinite(fraction) else 0.0
