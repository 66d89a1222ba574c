"""When things run: the control cycle at :00, :20 and :40 of the (simulated) clock, the fallback
minute, and the nightly maintenance, with APScheduler 3.

Each job computes the grid instant it serves from the clock when it runs: the latest one at or
before now, or the next one if it is at most :data:`EARLY_FRACTION` of a period away (a wake-up
a few milliseconds early); never an instant twice, nor one earlier than the last. The triggers
fire on the wall clock, which the simulated one follows (:mod:`service.clock`). A wall-clock jump
forward by more than a period is served as one run for the instant just passed (the instants
jumped over are not served late; the store shows the gap); a jump back serves nothing again, and
commands keep timestamps no earlier than the last one's. Jobs never overlap themselves
(``max_instances=1``), missed runs are coalesced into one, and the jobs run on the scheduler's
worker threads, off the API's event loop.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from datetime import UTC, datetime

from apscheduler.executors.pool import ThreadPoolExecutor
from apscheduler.schedulers.background import BackgroundScheduler
from apscheduler.triggers.interval import IntervalTrigger

from service.clock import SimClock

log = logging.getLogger(__name__)

MINUTE_S = 60
DAY_S = 86400
#: a run this early (fraction of the period) serves the coming instant
EARLY_FRACTION = 0.05


class Aligned:
    """Turns 'now' into the grid instant to serve, at most once each, never backwards."""

    def __init__(self, period_s: int) -> None:
        self.period_s = period_s
        self.last_s: int | None = None
        self._lock = threading.Lock()

    def instant(self, now_s: float) -> int:
        """The grid instant a run at ``now_s`` serves (see the module docstring)."""
        return math.floor(now_s / self.period_s + EARLY_FRACTION) * self.period_s

    def claim(self, now_s: float) -> int | None:
        t = self.instant(now_s)
        with self._lock:
            if self.last_s is not None and t <= self.last_s:
                return None
            self.last_s = t
            return t


class ControlScheduler:
    """The three jobs; ``start`` and ``shutdown``.

    Parameters
    ----------
    clock : the run's time base
    period_s : the control period (1200 s)
    cycle, minute, maintenance : called with (grid instant, now) in simulated UTC seconds
    """

    def __init__(self, clock: SimClock, period_s: int,
                 cycle: Callable[[int, float], None], minute: Callable[[int, float], None],
                 maintenance: Callable[[int, float], None]) -> None:
        self.clock = clock
        self.period_s = period_s
        self._jobs = {
            "cycle": (Aligned(period_s), cycle, period_s),
            "minute": (Aligned(MINUTE_S), minute, MINUTE_S),
            "maintenance": (Aligned(DAY_S), maintenance, DAY_S),
        }
        self._scheduler = BackgroundScheduler(
            timezone=UTC,
            executors={"default": ThreadPoolExecutor(max_workers=3)},
            job_defaults={"coalesce": True, "max_instances": 1},
        )

    def _wall_datetime(self, sim_s: float) -> datetime:
        return datetime.fromtimestamp(self.clock.wall_for(sim_s), tz=UTC)

    def start(self) -> None:
        now = self.clock.now_s()
        for name, (_, _, every_s) in self._jobs.items():
            first = (math.floor(now / every_s) + 1) * every_s
            wall_every = every_s / self.clock.speed
            self._scheduler.add_job(
                self.run_due,
                IntervalTrigger(seconds=wall_every, start_date=self._wall_datetime(first),
                                timezone=UTC),
                args=[name], id=name, name=name, misfire_grace_time=max(1, int(wall_every)),
            )
        self._scheduler.start()
        log.info("scheduler: cycles every %d s (%s), first at %s", self.period_s,
                 self.clock.describe(), self.next_cycle_s())

    def run_due(self, name: str) -> None:
        """One run of the job ``name``, as its trigger fires it (tests that drive time call it)."""
        aligned, job, _ = self._jobs[name]
        now = self.clock.now_s()
        t = aligned.claim(now)
        if t is None:
            return
        try:
            job(t, now)
        except Exception:  # a failing job must not stop the next run
            log.exception("scheduler: the %s job failed", name)

    def next_cycle_s(self) -> float:
        aligned = self._jobs["cycle"][0]
        now = self.clock.now_s()
        nxt = (math.floor(now / self.period_s) + 1) * self.period_s
        if aligned.last_s is not None:
            nxt = max(nxt, aligned.last_s + self.period_s)
        return float(nxt)

    def shutdown(self) -> None:
        if self._scheduler.running:
            self._scheduler.shutdown(wait=True)
