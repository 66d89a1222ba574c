"""When cycles run: the instant a run serves, wall-clock jumps forward and back with the real
APScheduler, and the two daylight-saving days of a year with exactly 72 cycles each in UTC and
the comfort band's day and night following local time."""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, tzinfo
from pathlib import Path
from typing import Any

import pytest

from models.timebase import BASE_PERIOD_S, parse_utc
from service.clock import SimClock
from service.config import RoomSettings, Settings, StoreSettings
from service.runtime import Runtime
from service.scheduler import EARLY_FRACTION, Aligned, ControlScheduler
from service.topics import Topics, sensor_payload


class RecordingLink:
    """Stands in for the MQTT link: keeps every command with the wall time it was handed over."""

    connected = True

    def __init__(self) -> None:
        self.commands: list[dict[str, Any]] = []
        self._lock = threading.Lock()

    def publish_command(self, topics: Topics, payload: bytes, expiry_s: int) -> bool:
        with self._lock:
            self.commands.append(json.loads(payload))
        return True

    def publish_status(self, topics: Topics, payload: bytes) -> None:
        pass

    def start(self) -> None:
        pass

    def stop(self, rooms: Any = ()) -> None:
        pass


def _runtime(tmp_path: Path, clock: SimClock, **room: Any) -> tuple[Runtime, RecordingLink]:
    settings = Settings(site="t", timezone="Europe/Zurich",
                        rooms=[RoomSettings(name="r", supply_mode="cooling", **room)],
                        store=StoreSettings(path=tmp_path / "s.sqlite"))
    runtime = Runtime.create(settings, clock, connect=False)
    link = RecordingLink()
    runtime.link = link  # type: ignore[assignment]
    runtime.rooms["r"].restore(clock.now_s())
    return runtime, link


def test_a_run_serves_the_instant_just_passed_or_one_a_moment_ahead() -> None:
    a = Aligned(1200)
    assert a.instant(2400.0) == 2400
    assert a.instant(2399.99) == 2400  # a wake-up a moment early
    assert a.instant(2400 - EARLY_FRACTION * 1200 - 1) == 1200
    assert a.instant(2400 + 0.9 * 1200) == 2400  # very late: still the instant just passed
    assert a.claim(3000.0) == 2400
    assert a.claim(3500.0) is None  # the same instant again
    assert a.claim(2300.0) is None  # an earlier one (the clock went back)
    assert a.claim(3600.0) == 3600


# -- wall-clock jumps, with the real APScheduler -------------------------------------------------

class SteppedWall:
    """The system clock with a step that a test can change (an NTP step, a manual change)."""

    def __init__(self) -> None:
        self.offset_s = 0.0

    def __call__(self) -> float:
        return time.time() + self.offset_s


@pytest.fixture
def stepped_wall(monkeypatch: pytest.MonkeyPatch) -> Iterator[SteppedWall]:
    """APScheduler reads the stepped clock too (its waits stay on the monotonic clock, as a
    real clock step leaves them)."""
    import apscheduler.executors.base as executors_base
    import apscheduler.schedulers.base as schedulers_base

    wall = SteppedWall()

    class SteppedDatetime(datetime):
        @classmethod
        def now(cls, tz: tzinfo | None = None) -> SteppedDatetime:
            d = datetime.fromtimestamp(wall(), tz=tz or UTC)
            return cls(d.year, d.month, d.day, d.hour, d.minute, d.second, d.microsecond,
                       d.tzinfo)

    monkeypatch.setattr(schedulers_base, "datetime", SteppedDatetime)
    monkeypatch.setattr(executors_base, "datetime", SteppedDatetime)
    yield wall


def _wait_periods(n: float, speed: float) -> None:
    time.sleep(n * BASE_PERIOD_S / speed)


@pytest.mark.slow  # waits on the real clock at 1200x
def test_clock_jumps_neither_double_nor_skip_a_cycle(tmp_path: Path,
                                                     stepped_wall: SteppedWall) -> None:
    speed = 1200.0  # one period a second
    start = parse_utc("2021-07-01T12:00:00Z")
    clock = SimClock(start + 1100, speed, stepped_wall(), wall_time=stepped_wall)
    runtime, link = _runtime(tmp_path, clock)
    feeding = threading.Event()

    def feed() -> None:  # the room temperature every simulated minute, from the same clock
        while not feeding.wait(30 / speed):
            runtime.on_message("icnn-mpc/t/r/sensor/room_temperature",
                               sensor_payload(24.0, clock.now_s()))

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    served: list[tuple[str, int, float]] = []
    marks: dict[str, int] = {}

    def cycle(t0: int, now: float) -> None:
        served.append(("cycle", t0, time.monotonic()))
        runtime.run_cycle(t0, now)

    scheduler = ControlScheduler(clock, BASE_PERIOD_S, cycle, runtime.run_minute,
                                 runtime.maintenance)
    scheduler.start()
    try:
        _wait_periods(3.3, speed)
        marks["back"] = len(served)
        stepped_wall.offset_s -= 1.5 * BASE_PERIOD_S / speed  # 30 simulated minutes back
        _wait_periods(3.0, speed)
        marks["small_forward"] = len(served)
        stepped_wall.offset_s += 0.4 * BASE_PERIOD_S / speed  # 8 minutes forward
        _wait_periods(2.5, speed)
        marks["big_forward"] = len(served)
        jumped_at = time.monotonic()
        stepped_wall.offset_s += 3.5 * BASE_PERIOD_S / speed  # 70 minutes forward
        _wait_periods(2.5, speed)
    finally:
        scheduler.shutdown()
        feeding.set()
        feeder.join()
    decisions = runtime.store.decisions("r", 0, 2**40)
    runtime.store.close()
    t0s = [t for _, t, _ in served]
    steps = [b - a for a, b in itertools.pairwise(t0s)]
    # no instant twice, none earlier than the last
    assert len(set(t0s)) == len(t0s) and steps and min(steps) > 0, t0s
    # every step is one period, except at the big jump forward: the instants jumped over are not
    # served late, and the instant just passed is served once, at once
    big = marks["big_forward"]
    assert all(s == BASE_PERIOD_S for i, s in enumerate(steps) if i != big - 1), (t0s, marks)
    assert steps[big - 1] in (4 * BASE_PERIOD_S, 5 * BASE_PERIOD_S), (t0s, marks)
    after = [w - jumped_at for _, _, w in served[big:]]
    assert after[0] < 1.05 * BASE_PERIOD_S / speed
    assert len(after) < 2 or after[1] - after[0] > 0.3 * BASE_PERIOD_S / speed  # no burst
    # and the clock going back published nothing with an earlier timestamp than before
    stamps = [parse_utc(c["ts"]) for c in link.commands]
    assert all(b >= a for a, b in itertools.pairwise(stamps))
    assert len(link.commands) > 3 * 20
    assert [d.time_s for d in decisions] == t0s


# -- daylight saving time ------------------------------------------------------------------------

def _drive(runtime: Runtime, scheduler: ControlScheduler, set_wall: Callable[[float], None],
           start_s: float, end_s: float, room_c: float) -> None:
    """Every simulated minute from ``start_s`` to ``end_s``: a reading, then the jobs as the
    scheduler's triggers would run them (the cycle job at :00, :20 and :40)."""
    t = start_s
    while t < end_s:
        set_wall(t)
        runtime.on_message("icnn-mpc/t/r/sensor/room_temperature", sensor_payload(room_c, t))
        if t % BASE_PERIOD_S == 0:
            scheduler.run_due("cycle")
        scheduler.run_due("minute")
        t += 60


@pytest.mark.slow  # two days of cycles through the controller
@pytest.mark.parametrize(("day_before", "change_day", "hours_before", "hours_on"), [
    # spring: CET (UTC+1) until 01:00 UTC on 28 March, CEST (UTC+2) after
    ("2021-03-27", "2021-03-28", (5, 21), (4, 20)),
    # autumn: CEST until 01:00 UTC on 31 October, CET after
    ("2021-10-30", "2021-10-31", (4, 20), (5, 21)),
])
def test_daylight_saving_days_have_72_cycles_and_a_band_in_local_time(
        tmp_path: Path, day_before: str, change_day: str, hours_before: tuple[int, int],
        hours_on: tuple[int, int]) -> None:
    wall = [0.0]
    start = parse_utc(f"{day_before}T00:00:00Z")
    clock = SimClock(start, 1.0, start, wall_time=lambda: wall[0])
    # 23.9 C: the thermostat cools at night (upper bound 23 C) and not by day (25 C); the plain
    # thermostat (commissioning's excitation would move the valve by day)
    runtime, link = _runtime(tmp_path, clock, commissioning={"enabled": False})
    scheduler = ControlScheduler(clock, BASE_PERIOD_S, runtime.run_cycle, runtime.run_minute,
                                 runtime.maintenance)

    def set_wall(t: float) -> None:
        wall[0] = t

    _drive(runtime, scheduler, set_wall, start, start + 3 * 86400, 23.9)
    decisions = runtime.store.decisions("r", 0, 2**40)
    runtime.store.close()
    for day, (day_from_h, day_to_h) in ((day_before, hours_before), (change_day, hours_on)):
        d0 = parse_utc(f"{day}T00:00:00Z")
        today = [d for d in decisions if d0 <= d.time_s < d0 + 86400]
        assert len(today) == 72, day
        assert [d.time_s - d0 for d in today] == [k * BASE_PERIOD_S for k in range(72)]
        closed_h = [(d.time_s - d0) / 3600 for d in today if d.duty == 0.0]
        # the cycles with the valve closed are exactly those of the local day, 06:00 to 22:00
        assert closed_h == [h / 3 for h in range(3 * day_from_h, 3 * day_to_h)], (day, closed_h)
    stamps = [parse_utc(c["ts"]) for c in link.commands]
    assert all(b >= a for a, b in itertools.pairwise(stamps))
