"""The pulse-width period of a room's valve, chosen from how its temperature swings.

Within a control period a pulse-width-modulated valve is open, then closed; a room whose air
responds within minutes swings by up to a kelvin inside a 20-minute pulse, one with a slow air
node hardly at all. While a room commissions, its excitation pulses at each candidate period in
turn, the least sampled next (:func:`measuring_period_s`). Each control period that one command
held throughout gives a sample: the spread of the room temperature's minute readings about
their drift, as the peak-to-peak of a triangle wave of that spread (:func:`detrended_swing_k`),
and the command's duty. Spreads add in quadrature, so the swing a period causes is the root of
the median squared swing of its samples at duties in :data:`PULSING_DUTIES` less that of the
samples whose valve did not switch (duty 0 or 1, the thermostat's shut or open periods
included: what the sensor's noise and the room's slow drift give anyway).
:func:`choose_pulse_period` keeps the longest candidate whose swing is within the tolerance:
the fewest switchings of the valve that keep the room steady.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

#: the periods a room may pulse at, longest first, s (shorter wears the valve's actuator, which
#: takes minutes to open anyway)
PULSE_PERIODS_S: tuple[int, ...] = (1200, 600, 300)
#: duties whose pulse switches the valve long enough each way to show the swing
PULSING_DUTIES = (0.2, 0.8)
#: a duty this close to 0 or 1 does not switch the valve within the period
STEADY_TOLERANCE = 0.02
#: a sample needs this many minute readings of its period
MIN_READINGS = 15


@dataclass(frozen=True)
class SwingSample:
    """One control period under one excitation command: its pulse period, s, its duty in
    [0, 1], and the room temperature's detrended range over the period, K."""

    period_s: int
    duty: float
    swing_k: float

    def pulsing(self) -> bool:
        return PULSING_DUTIES[0] <= self.duty <= PULSING_DUTIES[1]

    def steady(self) -> bool:
        return self.duty <= STEADY_TOLERANCE or self.duty >= 1.0 - STEADY_TOLERANCE


@dataclass(frozen=True)
class PulseChoice:
    """A chosen period, s, the swing each candidate caused, K (NaN: not measured), the samples
    of each, and the sentence an operator reads."""

    period_s: int
    swing_k: dict[int, float] = field(default_factory=dict)
    samples: dict[int, int] = field(default_factory=dict)
    reason: str = ""


def detrended_swing_k(times_s: ArrayLike, temperatures_c: ArrayLike) -> float:
    """The peak-to-peak of a triangle wave with the spread of ``temperatures_c`` about the
    chord from the first reading to the last (``times_s``, s, same length, sorted): sqrt(12)
    times the residuals' standard deviation, K. The readings span one control period, whose
    ends are at the same phase of every pulse, so the chord is the room's drift; a pulse's
    rise and fall are near straight, so its values are near uniform over its range, whatever
    the duty. NaN with fewer than :data:`MIN_READINGS` finite readings."""
    t = np.asarray(times_s, dtype=np.float64)
    y = np.asarray(temperatures_c, dtype=np.float64)
    keep = np.isfinite(t) & np.isfinite(y)
    t, y = t[keep], y[keep]
    if t.size < MIN_READINGS or t[-1] <= t[0]:
        return math.nan
    chord = y[0] + (y[-1] - y[0]) * (t - t[0]) / (t[-1] - t[0])
    return float(math.sqrt(12.0) * np.std(y - chord))


def pulsing_counts(samples: Sequence[SwingSample], candidates: Sequence[int]) -> dict[int, int]:
    """The number of pulsing samples of each candidate period."""
    counts = {int(p): 0 for p in candidates}
    for s in samples:
        if s.pulsing() and s.period_s in counts:
            counts[s.period_s] += 1
    return counts


def steady_count(samples: Sequence[SwingSample]) -> int:
    """The number of samples whose valve did not switch (the baseline's)."""
    return sum(1 for s in samples if s.steady())


def samples_to_doc(samples: Sequence[SwingSample]) -> list[list[float]]:
    """The samples as JSON rows ``[period_s, duty, swing_k]`` (the store's state document)."""
    return [[s.period_s, round(s.duty, 4), round(s.swing_k, 4)] for s in samples]


def samples_from_doc(rows: Sequence[Sequence[float]]) -> list[SwingSample]:
    """The samples of :func:`samples_to_doc`'s rows; TypeError or ValueError where a row is not
    one."""
    return [SwingSample(int(p), float(d), float(k)) for p, d, k in rows]


def measuring_period_s(samples: Sequence[SwingSample],
                       candidates: Sequence[int] = PULSE_PERIODS_S) -> int:
    """The candidate the excitation pulses at next: the one with the fewest pulsing samples so
    far, the longest of those tied (each gets its samples, however rarely the excitation
    acts)."""
    counts = pulsing_counts(samples, candidates)
    return min(counts, key=lambda p: (counts[p], -p))


def caused_swing_k(samples: Sequence[SwingSample], period_s: int) -> tuple[float, int]:
    """The swing pulses of ``period_s`` cause, K (NaN without a pulsing sample), and the number
    of pulsing samples it rests on (module docstring)."""
    pulsing = [s.swing_k ** 2 for s in samples if s.period_s == period_s and s.pulsing()]
    steady = [s.swing_k ** 2 for s in samples if s.steady()]
    if not pulsing:
        return math.nan, 0
    baseline = float(np.median(steady)) if steady else 0.0
    return math.sqrt(max(0.0, float(np.median(pulsing)) - baseline)), len(pulsing)


def choose_pulse_period(samples: Sequence[SwingSample], candidates: Sequence[int],
                        tolerance_k: float, min_samples: int) -> PulseChoice | None:
    """The longest of ``candidates`` whose caused swing is at most ``tolerance_k``, or the one
    of least swing where none is; None until every candidate has ``min_samples`` pulsing
    samples and at least ``min_samples`` steady ones exist."""
    ordered = sorted(set(int(c) for c in candidates), reverse=True)
    swings: dict[int, float] = {}
    counts: dict[int, int] = {}
    for period in ordered:
        swings[period], counts[period] = caused_swing_k(samples, period)
    steady = steady_count(samples)
    if min(counts.values()) < min_samples or steady < min_samples:
        return None
    within = [p for p in ordered if swings[p] <= tolerance_k]
    chosen = within[0] if within else min(ordered, key=lambda p: (swings[p], p))
    measured = ", ".join(f"{p} s {swings[p]:.2f} K" for p in ordered)
    if within:
        reason = (f"pulses of {chosen} s: the longest whose swing is within {tolerance_k:g} K "
                  f"(measured {measured})")
    else:
        reason = (f"pulses of {chosen} s: no period keeps the swing within {tolerance_k:g} K; "
                  f"the least swing (measured {measured})")
    return PulseChoice(chosen, swings, counts, reason)


@dataclass(frozen=True)
class SwingReport:
    """How much a room's pulses of ``period_s`` swing it: the caused swing, K (NaN until
    ``min_samples`` pulsing and steady samples exist), the pulsing and steady samples it rests
    on, and the tolerance it is judged against, K."""

    period_s: int
    swing_k: float
    pulsing_samples: int
    steady_samples: int
    tolerance_k: float

    @property
    def within(self) -> bool | None:
        """The swing is within the tolerance; None while not measured."""
        return None if math.isnan(self.swing_k) else self.swing_k <= self.tolerance_k

    def text(self) -> str:
        """For an operator: the swing, and what to do where it is too large."""
        head = f"pulses of {self.period_s} s"
        if self.within is None:
            return (f"{head}: swing being measured (pulsing samples {self.pulsing_samples}, "
                    f"steady {self.steady_samples})")
        measured = (f"{head} swing the room {self.swing_k:.2f} K ({self.pulsing_samples} "
                    f"samples)")
        if self.within:
            return f"{measured}, within {self.tolerance_k:g} K"
        shorter = [p for p in PULSE_PERIODS_S if p < self.period_s]
        hint = (f"a shorter pwm_period_s ({' or '.join(f'{p} s' for p in shorter)}), with "
                "models trained on data recorded at it, suits this room better"
                if shorter else "no shorter period is offered")
        return f"{measured}, more than {self.tolerance_k:g} K: {hint}"


def swing_report(samples: Sequence[SwingSample], period_s: int, tolerance_k: float,
                 min_samples: int) -> SwingReport:
    """The swing pulses of ``period_s`` cause (:func:`caused_swing_k`), once ``min_samples``
    pulsing samples of it and as many steady ones exist."""
    swing_k, pulsing = caused_swing_k(samples, period_s)
    steady = steady_count(samples)
    if pulsing < min_samples or steady < min_samples:
        swing_k = math.nan
    return SwingReport(int(period_s), swing_k, pulsing, steady, float(tolerance_k))
