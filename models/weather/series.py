"""Weather series: the grid convention, resampling, mapping a file to a period, time stamps.

Conventions of every weather module: a :class:`WeatherSeries` is a regular grid of intervals;
``time_s[i]`` (UTC epoch seconds) is the **start** of interval ``i``, of ``step_s`` seconds;
``solar_irradiance_w_m2[i]`` is the mean global horizontal irradiance over it, never negative
(night-time sensor noise is clipped to 0); ``ambient_temperature_c[i]`` is representative of it
(its mean, or a sample within it). A temperature at an instant (:func:`temperature_at`) is linear
between interval midpoints. :func:`resample` keeps every coarse interval's irradiance mean
exactly, so daily energy sums stay intact.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
from numpy.typing import NDArray

from models.errors import ConfigError, DataError
from models.timebase import format_utc

log = logging.getLogger(__name__)

_DAY_S = 86400


@dataclass(frozen=True, eq=False)
class WeatherSeries:
    """Weather on a regular grid of intervals (see the module docstring for the conventions).

    time_s : int64, shape (n,), interval starts, UTC epoch seconds, increasing by ``step_s``;
    ambient_temperature_c : shape (n,), C; solar_irradiance_w_m2 : shape (n,), W/m2, global
    horizontal interval means, >= 0; step_s : interval length, s.
    """

    time_s: NDArray[np.int64]
    ambient_temperature_c: NDArray[np.float64]
    solar_irradiance_w_m2: NDArray[np.float64]
    step_s: int

    def __post_init__(self) -> None:
        if int(self.step_s) != self.step_s or self.step_s <= 0:
            raise DataError(f"weather: step_s must be a positive integer, got {self.step_s!r}")
        t = np.array(self.time_s, dtype=np.int64)
        temp = np.array(self.ambient_temperature_c, dtype=np.float64)
        ghi = np.array(self.solar_irradiance_w_m2, dtype=np.float64)
        if t.ndim != 1 or t.size == 0:
            raise DataError(f"weather: expected a non-empty 1-d time_s, got shape {t.shape}")
        for name, values in (("ambient_temperature_c", temp), ("solar_irradiance_w_m2", ghi)):
            if values.shape != t.shape:
                raise DataError(f"weather: expected {name} of shape {t.shape}, got {values.shape}")
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:
                raise DataError(f"weather: {name} is not finite at time_s={int(t[bad[0]])}")
        if t.size > 1 and np.any(np.diff(t) != self.step_s):
            i = int(np.flatnonzero(np.diff(t) != self.step_s)[0])
            raise DataError(
                f"weather: time_s must step by {self.step_s} s; got {int(t[i + 1] - t[i])} s "
                f"after time_s={int(t[i])}"
            )
        if np.any(ghi < 0.0):
            raise DataError("weather: solar_irradiance_w_m2 must be >= 0")
        t.setflags(write=False)
        temp.setflags(write=False)
        ghi.setflags(write=False)
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "ambient_temperature_c", temp)
        object.__setattr__(self, "solar_irradiance_w_m2", ghi)
        object.__setattr__(self, "step_s", int(self.step_s))

    def __len__(self) -> int:
        return int(self.time_s.size)

    @property
    def start_s(self) -> int:
        """Start of the first interval, UTC epoch seconds."""
        return int(self.time_s[0])

    @property
    def end_s(self) -> int:
        """End of the last interval, UTC epoch seconds."""
        return int(self.time_s[-1]) + self.step_s

    def window(self, start_s: int, end_s: int) -> WeatherSeries:
        """The intervals in [start_s, end_s); both ends on the grid and inside the series."""
        if (start_s - self.start_s) % self.step_s or (end_s - self.start_s) % self.step_s:
            raise DataError(
                f"weather: window [{start_s}, {end_s}) is not on the {self.step_s} s grid "
                f"starting at {self.start_s}"
            )
        if start_s < self.start_s or end_s > self.end_s or end_s <= start_s:
            raise DataError(
                f"weather: window {format_utc(start_s)}..{format_utc(end_s)} is not inside "
                f"the series {format_utc(self.start_s)}..{format_utc(self.end_s)}"
            )
        i0 = (start_s - self.start_s) // self.step_s
        i1 = (end_s - self.start_s) // self.step_s
        return WeatherSeries(
            self.time_s[i0:i1],
            self.ambient_temperature_c[i0:i1],
            self.solar_irradiance_w_m2[i0:i1],
            self.step_s,
        )


# --------------------------------------------------------------------------------------------
# time helpers




# --------------------------------------------------------------------------------------------
# resampling and mapping to a period


def resample(weather: WeatherSeries, step_s: int) -> WeatherSeries:
    """The same weather on another step; one of the two steps must divide the other.

    Finer: temperature linear between interval midpoints; irradiance linear and rescaled to keep
    every coarse interval's mean exactly (an interval whose interpolation integrates to zero gets
    its mean as a constant). Coarser: means over whole coarse intervals (a partial one at the end
    is dropped).
    """
    old = weather.step_s
    if step_s <= 0:
        raise ConfigError(f"resample: step_s must be positive, got {step_s}")
    if step_s == old:
        return weather
    if old % step_s == 0:
        m = old // step_s
        n = len(weather)
        fine_t = weather.start_s + step_s * np.arange(n * m, dtype=np.int64)
        mid_old = weather.time_s + 0.5 * old
        mid_new = fine_t + 0.5 * step_s
        temp = np.interp(mid_new, mid_old, weather.ambient_temperature_c)
        ghi_lin = np.interp(mid_new, mid_old, weather.solar_irradiance_w_m2).reshape(n, m)
        target = weather.solar_irradiance_w_m2
        got = ghi_lin.mean(axis=1)
        scale = np.divide(target, got, out=np.zeros(n), where=got > 0.0)
        ghi = np.where((got > 0.0)[:, None], ghi_lin * scale[:, None], target[:, None])
        return WeatherSeries(fine_t, temp, ghi.ravel(), step_s)
    if step_s % old == 0:
        m = step_s // old
        n = len(weather) // m
        if n == 0:
            raise DataError(f"resample: a series of {len(weather)} x {old} s is shorter than "
                            f"one {step_s} s interval")
        t = weather.time_s[: n * m : m]
        temp = weather.ambient_temperature_c[: n * m].reshape(n, m).mean(axis=1)
        ghi = weather.solar_irradiance_w_m2[: n * m].reshape(n, m).mean(axis=1)
        return WeatherSeries(t, temp, ghi, step_s)
    raise ConfigError(f"resample: steps {old} s and {step_s} s: one must divide the other")


def weather_for_period(weather: WeatherSeries, start_s: int, end_s: int) -> WeatherSeries:
    """Weather for [start_s, end_s) on the series' grid, from a file that may be of another year.

    The rule: a period inside the series is taken as it is. Otherwise a series covering at least
    365 days is a typical year and repeats periodically with its own length (so a 2021 typical
    year drives 2021 exactly and other years up to a day's drift per leap day). Otherwise the
    period is shifted by whole calendar years to the series' year (June 2016 data drive any June),
    and refused with a DataError naming both ranges if it still does not fit.
    """
    step = weather.step_s
    lo = start_s - (start_s - weather.start_s) % step
    hi = end_s + (-(end_s - weather.start_s)) % step
    if weather.start_s <= lo and hi <= weather.end_s:
        return weather.window(lo, hi)
    n = (hi - lo) // step
    target_t = lo + step * np.arange(n, dtype=np.int64)
    length_s = weather.end_s - weather.start_s
    if length_s >= 365 * _DAY_S:
        source_t = weather.start_s + np.mod(target_t - weather.start_s, length_s)
    else:
        first = datetime.fromtimestamp(weather.start_s, tz=UTC)
        want = datetime.fromtimestamp(lo, tz=UTC)
        shifted = _replace_year(want, first.year)
        if shifted < first:
            shifted = _replace_year(want, first.year + 1)
        shift_s = int(want.timestamp() - shifted.timestamp())
        source_t = target_t - shift_s
        if source_t[0] < weather.start_s or source_t[-1] + step > weather.end_s:
            raise DataError(
                f"weather covers {format_utc(weather.start_s)}..{format_utc(weather.end_s)}; the "
                f"requested {format_utc(start_s)}..{format_utc(end_s)} is not inside it, also "
                "not after shifting by whole years, and the file is not a full typical year"
            )
        log.info("weather: period %s..%s taken from %s..%s (shifted by whole years)",
                 format_utc(start_s), format_utc(end_s), format_utc(int(source_t[0])),
                 format_utc(int(source_t[-1]) + step))
    index = (source_t - weather.start_s) // step
    return WeatherSeries(target_t, weather.ambient_temperature_c[index],
                         weather.solar_irradiance_w_m2[index], step)


def _replace_year(stamp: datetime, year: int) -> datetime:
    try:
        return stamp.replace(year=year)
    except ValueError:  # 29 February into a common year
        return stamp.replace(year=year, day=28)


def temperature_at(weather: WeatherSeries, time_s: NDArray[np.int64]) -> NDArray[np.float64]:
    """Ambient temperature in C at instants ``time_s``: linear between interval midpoints.

    Instants outside [start_s, end_s] raise DataError; within half a step of the ends the first or
    last value is held.
    """
    t = np.asarray(time_s, dtype=np.float64)
    if t.size and (t.min() < weather.start_s or t.max() > weather.end_s):
        raise DataError(f"forecast needs weather over {format_utc(t.min())}..{format_utc(t.max())}"
                        f"; the series covers {format_utc(weather.start_s)}.."
                        f"{format_utc(weather.end_s)}")
    mid = weather.time_s + 0.5 * weather.step_s
    return np.interp(t, mid, weather.ambient_temperature_c)


__all__: Sequence[str] = (
    "WeatherSeries",
    "resample",
    "temperature_at",
    "weather_for_period",
)
