"""Commissioning's excitation: a seeded multilevel valve signal that keeps inside the band.

While a room has no model, the thermostat keeps its band and the valve follows this signal
wherever the room is inside the band with a margin, so that the recorded data show the room's
response to the valve and not only the thermostat's hysteresis. The signal is a sequence of
segments of 1 to 6 base periods (20 to 120 minutes), each at one of the levels 0, 1/3, 2/3 and
1 of the valve's capacity and at another level than the segment before; within a 20-minute
period a level ``d`` opens the valve for its first ``round(20 d)`` minutes. Segment lengths
and levels are drawn from ``numpy``'s PCG64 seeded with ``(seed, UTC day)``, so the signal is
a function of the seed and the time alone: a restart continues it, and the seed reproduces it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from models.control.comfort import ComfortBand
from models.timebase import BASE_PERIOD_S, SECONDS_PER_DAY

#: the valve levels of the segments, share of the capacity
LEVELS: tuple[float, ...] = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
PERIODS_PER_DAY = SECONDS_PER_DAY // BASE_PERIOD_S


@dataclass(frozen=True)
class Excitation:
    """The signal (module docstring). seed : >= 0; margin_k : the excitation acts only where
    the room is at least this far inside the band, K, the band's tightest over the next
    ``lookahead_s`` (a room the excitation warmed by day is not above the night's band when it
    starts: the panels cannot cool it in heating); min_periods, max_periods : segment lengths,
    base periods."""

    seed: int
    margin_k: float = 0.5
    min_periods: int = 1
    max_periods: int = 6
    lookahead_s: int = 4 * 3600
    #: how far the duty moves around the thermostat's mean duty (:meth:`duty`)
    amplitude: float = 0.5

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ValueError(f"excitation: seed must be >= 0, got {self.seed}")
        if not (math.isfinite(self.margin_k) and self.margin_k >= 0.0):
            raise ValueError(f"excitation: margin_k must be >= 0, got {self.margin_k}")
        if not 0 <= self.lookahead_s <= SECONDS_PER_DAY:
            raise ValueError(f"excitation: lookahead_s must be in [0, 86400], got "
                             f"{self.lookahead_s}")
        if not (math.isfinite(self.amplitude) and 0.0 < self.amplitude <= 1.0):
            raise ValueError(f"excitation: amplitude must be in (0, 1], got {self.amplitude}")
        if not 1 <= self.min_periods <= self.max_periods <= PERIODS_PER_DAY:
            raise ValueError(f"excitation: need 1 <= min_periods <= max_periods <= "
                             f"{PERIODS_PER_DAY}, got {self.min_periods}, {self.max_periods}")

    def level(self, time_s: float) -> float:
        """The level of the segment holding ``time_s`` (UTC s), in [0, 1]."""
        day = int(time_s // SECONDS_PER_DAY)
        period = int(time_s % SECONDS_PER_DAY) // BASE_PERIOD_S
        return _day_levels(self.seed, day, self.min_periods, self.max_periods)[period]

    def duty(self, time_s: float, mean_duty: float) -> float:
        """The valve's duty in [0, 1] at ``time_s``: a centre moved by ``amplitude`` times the
        level's place in [-1, 1] (levels 0, 1/3, 2/3, 1: -1, -1/3, +1/3, +1), clipped. The
        centre is the one whose four clipped duties average the thermostat's recent
        ``mean_duty`` (:func:`centred_duty`; the mean itself away from 0 and 1): the
        excitation puts into the room, and into its mass, the heat the thermostat would have,
        also where the thermostat keeps the valve mostly open or shut. The segments move the
        valve, not the room's store of heat."""
        mean = min(1.0, max(0.0, mean_duty)) if math.isfinite(mean_duty) else 0.5
        centre = centred_duty(mean, self.amplitude)
        return min(1.0, max(0.0, centre + self.amplitude * _place(self.level(time_s))))

    def minute_duty(self, time_s: float) -> float:
        """1.0 (open) or 0.0 for the minute starting at ``time_s``: a level ``d`` opens the
        valve for the first ``round(20 d)`` minutes of its 20-minute period."""
        minute = int(time_s % BASE_PERIOD_S) // 60
        open_minutes = round(self.level(time_s) * BASE_PERIOD_S / 60)
        return 1.0 if minute < open_minutes else 0.0

    def inside(self, room_c: float, time_s: float, band: ComfortBand) -> bool:
        """The room is at least ``margin_k`` inside ``band``'s tightest bounds over
        [``time_s``, ``time_s + lookahead_s``] (a NaN is not)."""
        if not math.isfinite(room_c):
            return False
        times = time_s + np.arange(0.0, self.lookahead_s + 1.0, BASE_PERIOD_S)
        lower, upper = band.bounds(times)
        return (float(lower.max()) + self.margin_k <= room_c
                <= float(upper.min()) - self.margin_k)


def _place(level: float) -> float:
    """A level's place in [-1, 1]."""
    return 2.0 * level - 1.0


def centred_duty(mean_duty: float, amplitude: float) -> float:
    """The centre ``c`` whose duties ``clip(c + amplitude * place, 0, 1)`` over the four levels'
    places average ``mean_duty`` (in [0, 1]); ``mean_duty`` itself where no duty clips. The
    average grows with ``c``, continuously, so bisection finds it to 1e-9."""
    places = [_place(level) for level in LEVELS]

    def average(centre: float) -> float:
        return sum(min(1.0, max(0.0, centre + amplitude * x)) for x in places) / len(places)

    if abs(average(mean_duty) - mean_duty) < 1e-12:
        return mean_duty
    low, high = mean_duty - amplitude, mean_duty + amplitude
    if average(low) >= mean_duty:
        return low
    if average(high) <= mean_duty:
        return high
    while high - low > 1e-9:
        middle = 0.5 * (low + high)
        if average(middle) < mean_duty:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


@lru_cache(maxsize=64)
def _day_levels(seed: int, day: int, min_periods: int, max_periods: int) -> tuple[float, ...]:
    """The level of every base period of UTC day ``day``: segments drawn from the day's own
    stream (a segment does not run over midnight)."""
    rng = np.random.Generator(np.random.PCG64([seed, day]))
    levels: list[float] = []
    index = int(rng.integers(0, len(LEVELS)))
    while len(levels) < PERIODS_PER_DAY:
        length = int(rng.integers(min_periods, max_periods + 1))
        levels.extend([LEVELS[index]] * length)
        # the next segment at another level, so that every segment is a step
        index = (index + 1 + int(rng.integers(0, len(LEVELS) - 1))) % len(LEVELS)
    return tuple(levels[:PERIODS_PER_DAY])
