"""The simulated time base shared by every process of a run (controller, room, backtest, demo).

    sim_s = clock_start_s + speed * (wall_s - anchor_wall_s)

``--clock-start`` is the simulated time at the anchor (default: the anchor, so that speed 1 is
wall time); ``--speed`` the simulated seconds per wall-clock second (default 1);
``--clock-anchor`` the wall-clock instant (UTC) of ``clock-start``, by default now **rounded down
to a whole minute**: processes started with the same start and speed within one wall-clock minute
share a time base, and processes started further apart must be given the same anchor.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from models.errors import ConfigError
from models.timebase import format_utc, parse_utc


@dataclass(frozen=True)
class SimClock:
    """A simulated clock: ``now_s()`` in UTC epoch seconds of the simulated time base.

    start_s : simulated time at the anchor, UTC epoch seconds; speed : simulated seconds per
    wall-clock second, > 0; anchor_wall_s : wall-clock time (UTC epoch seconds) at which
    simulated time is ``start_s``; wall_time : the wall clock (``time.time``; tests replace it).
    """

    start_s: float
    speed: float = 1.0
    anchor_wall_s: float = 0.0
    wall_time: Callable[[], float] = field(default=time.time, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and 0.0 < self.speed <= 1e6):
            raise ConfigError(f"clock: speed must be in (0, 1e6], got {self.speed!r}")
        if not (math.isfinite(self.start_s) and math.isfinite(self.anchor_wall_s)):
            raise ConfigError("clock: start and anchor must be finite")

    @classmethod
    def create(
        cls,
        start: str | float | None = None,
        speed: float = 1.0,
        anchor: str | float | None = None,
        wall_time: Callable[[], float] = time.time,
    ) -> SimClock:
        """A clock by the module's rule; ``start`` and ``anchor`` as ISO 8601 or epoch seconds."""
        if anchor is None:
            anchor_s = math.floor(wall_time() / 60.0) * 60.0
        else:
            anchor_s = _seconds("clock-anchor", anchor)
        start_s = anchor_s if start is None else _seconds("clock-start", start)
        return cls(start_s, float(speed), anchor_s, wall_time)

    def now_s(self) -> float:
        """Current simulated time, UTC epoch seconds."""
        return self.start_s + self.speed * (self.wall_time() - self.anchor_wall_s)

    def wall_for(self, sim_time_s: float) -> float:
        """The wall-clock time at which simulated time reaches ``sim_time_s``."""
        return self.anchor_wall_s + (sim_time_s - self.start_s) / self.speed

    def sleep_until(self, sim_time_s: float, stop: threading.Event | None = None) -> bool:
        """Block until simulated time reaches ``sim_time_s``; False if ``stop`` is set.

        ``stop`` is looked at before the time, so a caller that runs behind the clock (every
        target already past) still stops when asked.
        """
        while True:
            if stop is not None and stop.is_set():
                return False
            remaining = self.wall_for(sim_time_s) - self.wall_time()
            if remaining <= 0.0:
                return True
            if stop is None:
                time.sleep(remaining)
            elif stop.wait(remaining):
                return False

    def describe(self) -> str:
        return (f"simulated time {format_utc(self.start_s)} at wall "
                f"{format_utc(self.anchor_wall_s)}, speed {self.speed:g}")


def _seconds(key: str, value: str | float) -> float:
    if isinstance(value, int | float):
        return float(value)
    try:
        return float(parse_utc(value))
    except ValueError as exc:
        raise ConfigError(f"--{key}: {exc}") from None


def add_clock_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--clock-start``, ``--speed`` and ``--clock-anchor`` options of every sim command."""
    parser.add_argument("--clock-start", default=None, metavar="ISO8601",
                        help="simulated time at the anchor (default: the anchor, i.e. wall time)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="simulated seconds per wall-clock second (default: 1, real time)")
    parser.add_argument("--clock-anchor", default=None, metavar="ISO8601",
                        help="wall-clock UTC instant at which simulated time equals clock-start "
                        "(default: now, rounded down to a whole minute)")


def clock_from_args(args: argparse.Namespace) -> SimClock:
    return SimClock.create(args.clock_start, args.speed, args.clock_anchor)
