"""Weather for the simulated room and the MPC: files, synthetic weather, resampling, forecasts.

Conventions, used by every function here:

- A :class:`WeatherSeries` is a regular grid of intervals. ``time_s[i]`` (UTC epoch seconds) is the
  **start** of interval ``i``, which lasts ``step_s`` seconds. ``solar_irradiance_w_m2[i]`` is the
  mean global horizontal irradiance over that interval; ``ambient_temperature_c[i]`` is the
  temperature representative of it (its mean, or a sample within it for 1-minute data).
- A :class:`WeatherForecast` follows the measurement table instead: ``time_s[k]`` is the **end** of
  forecast interval ``k``; ``ambient_temperature_c[k]`` is the temperature at that instant (linear
  between the weather's interval midpoints) and ``solar_irradiance_w_m2[k]`` the mean over the
  interval, so a forecast row and a measurement row with the same timestamp mean the same thing.
  The first interval starts at the forecast origin.
- Irradiance is never negative: night-time sensor noise (-1 W/m2 in real records) is clipped to 0.

Reading files (:func:`read_weather`):

- CSV (``timestamp_utc, ambient_temperature_c, ghi_w_m2, ...``, the files of the project's shared
  weather folder): by default a row's timestamp is the start of the interval it describes
  (``label="start"``; ``label="end"`` for loggers that stamp the end).
- EnergyPlus EPW: 8 header lines, then hourly rows. Hour ``h`` (1..24) of a row is the **end** of an
  interval in local standard time; the LOCATION line carries the offset from UTC in hours, which is
  used to convert to UTC. Dry-bulb temperature (field 7) is a sample at the hour: the interval value
  is the mean of the samples at its two ends. Global horizontal radiation (field 14, Wh/m2 over the
  hour) is the interval mean in W/m2. Missing-value markers (99.9 C, 9999 Wh/m2) count as gaps.
  A typical-year file mixes years; every row is placed in one year (the first row's, or ``year``).

Gaps (missing fields or missing rows), per column:

- up to ``max_interpolate_s`` (default 60 min): linear interpolation (held at the ends of the file);
- longer, up to ``max_gap_s`` (default 12 h): filled with the values at the same time of day on the
  nearest day before (else after) that has them, and reported by a logged warning with their count;
- longer than ``max_gap_s``: :class:`~models.errors.DataError` naming the column and the first
  missing timestamp.

Resampling (:func:`resample`) to a finer step: temperature is interpolated linearly between interval
midpoints; irradiance is interpolated the same way and then rescaled within every coarse interval so
that its mean over the interval is preserved exactly (an interval whose interpolation integrates to
zero gets its mean as a constant). This keeps daily energy sums intact, stays non-negative and
avoids the staircase of a piecewise-constant spread. To a coarser step both are interval means.
"""

from __future__ import annotations

import calendar
import csv
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from models.errors import ConfigError, DataError

log = logging.getLogger(__name__)

#: Dübendorf (Empa NEST, UMAR)
DUEBENDORF_LATITUDE_DEG = 47.40
DUEBENDORF_LONGITUDE_DEG = 8.61

_TEMPERATURE_RANGE_C = (-60.0, 60.0)
_IRRADIANCE_MIN_W_M2 = -50.0  # below: a broken record, not night-time noise
_IRRADIANCE_MAX_W_M2 = 2000.0
_DAY_S = 86400


@dataclass(frozen=True, eq=False)
class WeatherSeries:
    """Weather on a regular grid of intervals (see the module docstring for the conventions).

    Parameters
    ----------
    time_s : ndarray of int64, shape (n,)
        Start of every interval, UTC epoch seconds, increasing by ``step_s``.
    ambient_temperature_c : ndarray, shape (n,), C
    solar_irradiance_w_m2 : ndarray, shape (n,), W/m2, global horizontal, interval means, >= 0
    step_s : int
        Interval length in seconds.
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


@dataclass(frozen=True, eq=False)
class WeatherForecast:
    """A weather forecast on the measurement table's convention.

    Parameters
    ----------
    time_s : ndarray of int64, shape (n,)
        End of every forecast interval, UTC epoch seconds: ``origin_s + step_s * (1..n)``.
    ambient_temperature_c : ndarray, shape (n,), C, at ``time_s``
    solar_irradiance_w_m2 : ndarray, shape (n,), W/m2, means over the intervals, >= 0
    step_s : int
    """

    time_s: NDArray[np.int64]
    ambient_temperature_c: NDArray[np.float64]
    solar_irradiance_w_m2: NDArray[np.float64]
    step_s: int

    def __post_init__(self) -> None:
        series = WeatherSeries(
            self.time_s, self.ambient_temperature_c, self.solar_irradiance_w_m2, self.step_s
        )
        object.__setattr__(self, "time_s", series.time_s)
        object.__setattr__(self, "ambient_temperature_c", series.ambient_temperature_c)
        object.__setattr__(self, "solar_irradiance_w_m2", series.solar_irradiance_w_m2)

    @property
    def origin_s(self) -> int:
        """Start of the first forecast interval (the time the forecast was made for)."""
        return int(self.time_s[0]) - self.step_s


@dataclass(frozen=True)
class ForecastError:
    """Error added to a perfect forecast; all zero (the default) gives the true future.

    Temperature: an AR(1) error e_k = ar * e_{k-1} + w_k, w_k ~ N(0, sigma^2), e_0 ~ N(0, sigma^2),
    with sigma such that e_k grows towards ``temperature_std_k`` at long lead times.
    Irradiance: multiplicative, I_k * max(0, 1 + r_k), r_k an AR(1) of stationary standard
    deviation ``irradiance_rel_std``.
    """

    temperature_std_k: float = 0.0
    temperature_ar: float = 0.95
    irradiance_rel_std: float = 0.0
    irradiance_ar: float = 0.8

    def __post_init__(self) -> None:
        for key in ("temperature_std_k", "irradiance_rel_std"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"forecast error: {key} must be finite and >= 0, got {value!r}")
        for key in ("temperature_ar", "irradiance_ar"):
            value = getattr(self, key)
            if not (0.0 <= value < 1.0):
                raise ConfigError(f"forecast error: {key} must be in [0, 1), got {value!r}")


@dataclass(frozen=True)
class SyntheticClimate:
    """Parameters of :func:`synthetic_weather`; defaults resemble Dübendorf (Swiss plateau)."""

    latitude_deg: float = DUEBENDORF_LATITUDE_DEG
    longitude_deg: float = DUEBENDORF_LONGITUDE_DEG
    mean_temperature_c: float = 9.5
    seasonal_amplitude_k: float = 9.5
    warmest_day_of_year: float = 201.0
    daily_amplitude_k: float = 5.5
    synoptic_std_k: float = 3.0
    mean_cloudiness: float = 0.6
    cloud_beta_sum: float = 1.6
    hourly_cloud_std: float = 0.25
    cloud_exponent: float = 2.0
    periods_days: tuple[float, ...] = field(default=(3.1, 4.7, 6.3, 9.1, 13.7, 21.0))

    def __post_init__(self) -> None:
        if not (-90.0 <= self.latitude_deg <= 90.0):
            raise ConfigError(f"synthetic weather: latitude_deg out of range: {self.latitude_deg}")
        if not (-180.0 <= self.longitude_deg <= 180.0):
            raise ConfigError(
                f"synthetic weather: longitude_deg out of range: {self.longitude_deg}"
            )
        if not (0.0 < self.mean_cloudiness < 1.0):
            raise ConfigError(
                f"synthetic weather: mean_cloudiness must be in (0, 1), got {self.mean_cloudiness}"
            )


# --------------------------------------------------------------------------------------------
# time helpers


def format_utc(time_s: float) -> str:
    """ISO 8601 UTC with a ``Z``, whole seconds: ``2026-07-01T12:00:00Z``."""
    return datetime.fromtimestamp(int(time_s), tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def parse_utc(text: str) -> int:
    """UTC epoch seconds of an ISO 8601 date or date-time; a naive value is taken as UTC."""
    try:
        stamp = datetime.fromisoformat(text.strip())
    except ValueError as exc:
        raise DataError(f"not an ISO 8601 timestamp: {text!r}") from exc
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=UTC)
    return math.floor(stamp.timestamp())


# --------------------------------------------------------------------------------------------
# readers


def read_weather(
    path: str | Path,
    *,
    max_interpolate_s: int = 3600,
    max_gap_s: int = 12 * 3600,
    label: Literal["start", "end"] = "start",
    year: int | None = None,
) -> WeatherSeries:
    """Read a weather CSV or EPW file (by its suffix ``.epw``); see the module docstring."""
    path = Path(path)
    if path.suffix.lower() == ".epw":
        return read_epw(path, max_interpolate_s=max_interpolate_s, max_gap_s=max_gap_s, year=year)
    return read_weather_csv(path, max_interpolate_s=max_interpolate_s, max_gap_s=max_gap_s,
                            label=label)


def read_weather_csv(
    path: str | Path,
    *,
    max_interpolate_s: int = 3600,
    max_gap_s: int = 12 * 3600,
    label: Literal["start", "end"] = "start",
) -> WeatherSeries:
    """Read a CSV with columns ``timestamp_utc, ambient_temperature_c, ghi_w_m2`` (others ignored).

    Raises
    ------
    DataError
        Missing column, unparseable or non-increasing timestamp, non-numeric or implausible value,
        or a gap longer than ``max_gap_s``; the message names the column and the line.
    """
    if label not in ("start", "end"):
        raise ConfigError(f"weather csv: label must be 'start' or 'end', got {label!r}")
    path = Path(path)
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise DataError(f"weather file {path}: cannot open: {exc.strerror}") from exc
    with handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise DataError(f"weather file {path}: empty")
        header = [h.strip() for h in header]
        columns = ("timestamp_utc", "ambient_temperature_c", "ghi_w_m2")
        for column in columns:
            if column not in header:
                raise DataError(f"weather file {path}: missing column {column!r} (has {header})")
        i_t, i_temp, i_ghi = (header.index(c) for c in columns)
        stamps: list[int] = []
        temps: list[float] = []
        ghis: list[float] = []
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) < len(header):
                raise DataError(
                    f"weather file {path}, line {line_no}: expected {len(header)} fields, "
                    f"got {len(row)}"
                )
            try:
                stamps.append(parse_utc(row[i_t]))
            except DataError as exc:
                raise DataError(
                    f"weather file {path}, line {line_no}, column 'timestamp_utc': {exc}"
                ) from None
            temps.append(_field(path, line_no, "ambient_temperature_c", row[i_temp]))
            ghis.append(_field(path, line_no, "ghi_w_m2", row[i_ghi]))
    if not stamps:
        raise DataError(f"weather file {path}: no data rows")
    time_s = np.asarray(stamps, dtype=np.int64)
    step_s = _infer_step(path, time_s, first_line=2)
    if label == "end":
        time_s = time_s - step_s
    return _build_series(
        str(path), time_s, np.asarray(temps), np.asarray(ghis), step_s,
        ("ambient_temperature_c", "ghi_w_m2"), first_line=2,
        max_interpolate_s=max_interpolate_s, max_gap_s=max_gap_s,
    )


def read_epw(
    path: str | Path,
    *,
    max_interpolate_s: int = 3600,
    max_gap_s: int = 12 * 3600,
    year: int | None = None,
) -> WeatherSeries:
    """Read an EnergyPlus weather file into hourly intervals in UTC (see the module docstring)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise DataError(f"weather file {path}: cannot open: {exc.strerror}") from exc
    if len(lines) < 9 or not lines[0].upper().startswith("LOCATION"):
        raise DataError(f"weather file {path}: not an EPW file (expected a LOCATION line 1 "
                        "and 8 header lines)")
    location = lines[0].split(",")
    try:
        tz_offset_h = float(location[8])
    except (IndexError, ValueError) as exc:
        raise DataError(
            f"weather file {path}, line 1: LOCATION field 9 (time zone) must be a number"
        ) from exc
    if not -14.0 <= tz_offset_h <= 14.0:
        raise DataError(f"weather file {path}, line 1: time zone {tz_offset_h} h out of range")
    rows: list[tuple[int, int, int, int, int]] = []  # line, year, month, day, hour
    samples: list[float] = []
    ghis: list[float] = []
    for line_no, line in enumerate(lines[8:], start=9):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) < 14:
            raise DataError(f"weather file {path}, line {line_no}: expected at least 14 fields, "
                            f"got {len(fields)}")
        try:
            row_year, month, day, hour = (int(float(fields[i])) for i in range(4))
        except ValueError as exc:
            raise DataError(f"weather file {path}, line {line_no}: year, month, day, hour must "
                            "be integers") from exc
        if not 1 <= hour <= 24:
            raise DataError(f"weather file {path}, line {line_no}: hour {hour} not in 1..24")
        rows.append((line_no, row_year, month, day, hour))
        temp = _field(path, line_no, "dry bulb temperature (field 7)", fields[6])
        ghi = _field(path, line_no, "global horizontal radiation (field 14)", fields[13])
        samples.append(math.nan if temp >= 99.9 else temp)
        ghis.append(math.nan if ghi >= 9999.0 else ghi)
    if not rows:
        raise DataError(f"weather file {path}: no data rows")
    base_year = year if year is not None else rows[0][1]
    if year is None and calendar.isleap(base_year) and not any(
        r[2] == 2 and r[3] == 29 for r in rows
    ):
        base_year -= 1  # a typical year without 29 February placed in a leap year: use a common one
    ends: list[int] = []
    for line_no, _, month, day, hour in rows:
        try:
            local_end = datetime(base_year, month, day, tzinfo=UTC) + timedelta(hours=hour)
        except ValueError as exc:
            raise DataError(f"weather file {path}, line {line_no}: no date {base_year}-{month}-"
                            f"{day} ({exc})") from exc
        ends.append(int(local_end.timestamp() - tz_offset_h * 3600.0))
    end_s = np.asarray(ends, dtype=np.int64)
    step_s = _infer_step(path, end_s, first_line=9)
    if step_s != 3600:
        raise DataError(f"weather file {path}: expected hourly rows, got a step of {step_s} s")
    sample = np.asarray(samples)
    # The interval [end - 1 h, end) gets the mean of its two end samples (the first: its own).
    interval_temp = sample.copy()
    interval_temp[1:] = 0.5 * (sample[1:] + sample[:-1])
    interval_temp[1:][np.isnan(sample[:-1])] = sample[1:][np.isnan(sample[:-1])]
    return _build_series(
        str(path), end_s - step_s, interval_temp, np.asarray(ghis), step_s,
        ("dry bulb temperature (field 7)", "global horizontal radiation (field 14)"),
        first_line=9, max_interpolate_s=max_interpolate_s, max_gap_s=max_gap_s,
    )


def _field(path: Path, line_no: int, column: str, text: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise DataError(
            f"weather file {path}, line {line_no}, column {column!r}: not a number: {text!r}"
        ) from None
    if not math.isfinite(value):
        raise DataError(f"weather file {path}, line {line_no}, column {column!r}: {text!r}")
    return value


def _infer_step(path: Path, time_s: NDArray[np.int64], first_line: int) -> int:
    if time_s.size < 2:
        raise DataError(f"weather file {path}: needs at least two rows")
    diffs = np.diff(time_s)
    bad = np.flatnonzero(diffs <= 0)
    if bad.size:
        raise DataError(f"weather file {path}, line {first_line + int(bad[0]) + 1}: timestamp "
                        "not after the previous one")
    values, counts = np.unique(diffs, return_counts=True)
    step_s = int(values[np.argmax(counts)])
    bad = np.flatnonzero(diffs % step_s)
    if bad.size:
        raise DataError(f"weather file {path}, line {first_line + int(bad[0]) + 1}: timestamp "
                        f"off the {step_s} s grid")
    return step_s


def _build_series(
    source: str,
    time_s: NDArray[np.int64],
    temperature_c: NDArray[np.float64],
    irradiance_w_m2: NDArray[np.float64],
    step_s: int,
    names: tuple[str, str],
    *,
    first_line: int,
    max_interpolate_s: int,
    max_gap_s: int,
) -> WeatherSeries:
    """Place rows on the full grid, check ranges, fill gaps, clip night-time noise."""
    if max_interpolate_s < 0 or max_gap_s < max_interpolate_s:
        raise ConfigError(f"weather: need 0 <= max_interpolate_s <= max_gap_s, got "
                          f"{max_interpolate_s}, {max_gap_s}")
    lo, hi = _TEMPERATURE_RANGE_C
    for name, values, low, high in (
        (names[0], temperature_c, lo, hi),
        (names[1], irradiance_w_m2, _IRRADIANCE_MIN_W_M2, _IRRADIANCE_MAX_W_M2),
    ):
        bad = np.flatnonzero((values < low) | (values > high))
        if bad.size:
            i = int(bad[0])
            raise DataError(f"weather file {source}, line {first_line + i}, column {name!r}: "
                            f"{values[i]} outside the plausible range [{low}, {high}]")
    n = int((time_s[-1] - time_s[0]) // step_s) + 1
    index = (time_s - time_s[0]) // step_s
    grid_t = time_s[0] + step_s * np.arange(n, dtype=np.int64)
    filled = []
    for name, values in ((names[0], temperature_c), (names[1], irradiance_w_m2)):
        full = np.full(n, np.nan)
        full[index] = values
        filled.append(_fill_gaps(source, name, grid_t, full, step_s, max_interpolate_s, max_gap_s))
    negative = int(np.count_nonzero(filled[1] < 0.0))
    if negative:
        log.debug("%s: clipped %d negative irradiance values to 0", source, negative)
    return WeatherSeries(grid_t, filled[0], np.maximum(filled[1], 0.0), step_s)


def _fill_gaps(
    source: str,
    name: str,
    time_s: NDArray[np.int64],
    values: NDArray[np.float64],
    step_s: int,
    max_interpolate_s: int,
    max_gap_s: int,
) -> NDArray[np.float64]:
    missing = np.isnan(values)
    if not missing.any():
        return values
    if missing.all():
        raise DataError(f"weather file {source}: column {name!r} has no values")
    edges = np.diff(np.concatenate(([0], missing.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    present = np.flatnonzero(~missing)
    out = values.copy()
    out[missing] = np.interp(time_s[missing], time_s[present], values[present])
    per_day = _DAY_S // step_s if _DAY_S % step_s == 0 else 0
    long_gaps = 0
    long_points = 0
    for a, b in zip(starts, stops, strict=True):
        length_s = int(b - a) * step_s
        if length_s <= max_interpolate_s:
            continue
        if length_s > max_gap_s or per_day == 0:
            raise DataError(
                f"weather file {source}: column {name!r} has a gap of {length_s / 3600:.1f} h "
                f"from {format_utc(int(time_s[a]))} (longer than max_gap_s={max_gap_s} s)"
            )
        long_gaps += 1
        long_points += int(b - a)
        for i in range(int(a), int(b)):
            out[i] = _same_time_other_day(values, missing, i, per_day, source, name, time_s)
    if long_gaps:
        log.warning("%s: column %r: %d gaps longer than %d s (%d values) filled from the same "
                    "time of day on a neighbouring day", source, name, long_gaps,
                    max_interpolate_s, long_points)
    short = int(missing.sum()) - long_points
    if short:
        log.debug("%s: column %r: %d missing values interpolated", source, name, short)
    return out


def _same_time_other_day(
    values: NDArray[np.float64],
    missing: NDArray[np.bool_],
    i: int,
    per_day: int,
    source: str,
    name: str,
    time_s: NDArray[np.int64],
) -> float:
    n = values.size
    for k in range(1, n // per_day + 2):
        for j in (i - k * per_day, i + k * per_day):
            if 0 <= j < n and not missing[j]:
                return float(values[j])
    raise DataError(f"weather file {source}: column {name!r}: cannot fill the gap at "
                    f"{format_utc(int(time_s[i]))} from another day")


# --------------------------------------------------------------------------------------------
# resampling and mapping to a period


def resample(weather: WeatherSeries, step_s: int) -> WeatherSeries:
    """The same weather on another step; one of the two steps must divide the other.

    Finer: linear temperature between interval midpoints; irradiance linear and rescaled to keep
    every coarse interval's mean exactly. Coarser: means over whole coarse intervals (a partial
    coarse interval at the end is dropped).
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


# --------------------------------------------------------------------------------------------
# solar geometry and synthetic weather


def solar_cos_zenith(
    time_s: NDArray[np.float64] | NDArray[np.int64],
    latitude_deg: float = DUEBENDORF_LATITUDE_DEG,
    longitude_deg: float = DUEBENDORF_LONGITUDE_DEG,
) -> NDArray[np.float64]:
    """Cosine of the solar zenith angle at UTC epoch seconds ``time_s`` (any shape).

    NOAA's low-precision formulas (Spencer's series for declination and equation of time);
    accurate to a few tenths of a degree, plenty for building gains.
    """
    t = np.asarray(time_s, dtype=np.float64)
    days = t / _DAY_S
    year_start = (
        np.floor(days).astype("datetime64[D]").astype("datetime64[Y]").astype("datetime64[D]")
    ).astype(np.float64)
    gamma = 2.0 * np.pi / 365.0 * (days - year_start)
    eqtime_min = 229.18 * (0.000075 + 0.001868 * np.cos(gamma) - 0.032077 * np.sin(gamma)
                           - 0.014615 * np.cos(2 * gamma) - 0.040849 * np.sin(2 * gamma))
    decl = (0.006918 - 0.399912 * np.cos(gamma) + 0.070257 * np.sin(gamma)
            - 0.006758 * np.cos(2 * gamma) + 0.000907 * np.sin(2 * gamma)
            - 0.002697 * np.cos(3 * gamma) + 0.00148 * np.sin(3 * gamma))
    true_solar_min = np.mod(t, _DAY_S) / 60.0 + eqtime_min + 4.0 * longitude_deg
    hour_angle = np.deg2rad(true_solar_min / 4.0 - 180.0)
    lat = np.deg2rad(latitude_deg)
    cosz: NDArray[np.float64] = (
        np.sin(lat) * np.sin(decl) + np.cos(lat) * np.cos(decl) * np.cos(hour_angle)
    )
    return cosz


def clear_sky_ghi(
    time_s: NDArray[np.float64] | NDArray[np.int64],
    latitude_deg: float = DUEBENDORF_LATITUDE_DEG,
    longitude_deg: float = DUEBENDORF_LONGITUDE_DEG,
) -> NDArray[np.float64]:
    """Clear-sky global horizontal irradiance in W/m2 (Haurwitz model) at ``time_s``, any shape."""
    cosz = solar_cos_zenith(time_s, latitude_deg, longitude_deg)
    safe = np.maximum(cosz, 1e-6)
    return np.where(cosz > 0.0, 1098.0 * safe * np.exp(-0.057 / safe), 0.0)


def synthetic_weather(
    start_s: int,
    days: float,
    seed: int,
    *,
    step_s: int = 60,
    climate: SyntheticClimate | None = None,
) -> WeatherSeries:
    """Synthetic weather for [start_s, start_s + days): seasons, days, weather systems, clouds.

    Temperature: annual cosine (warmest on ``warmest_day_of_year``) + daily cosine (warmest at
    15:00 solar time, damped by clouds) + a synoptic anomaly (sum of sinusoids of 3 to 21 days with
    random phases) + a warm anomaly on clear days. Irradiance: clear-sky (Haurwitz) x cloud
    transmission 1 - 0.75 c^k (Kasten-Czeplak form; k = 2 gives the Swiss plateau's 1,150 to
    1,250 kWh/m2 a year), with a daily cloud cover c drawn from a beta distribution and varied
    hour by hour.

    Every random quantity is a function of ``seed`` and the calendar day or hour it belongs to, so
    windows of the same seed agree where they overlap (a long run can be generated in pieces).

    Returns
    -------
    WeatherSeries
        ``ceil(days * 86400 / step_s)`` intervals of ``step_s`` seconds from ``start_s``.
    """
    c = climate or SyntheticClimate()
    if not (days > 0 and math.isfinite(days)):
        raise ConfigError(f"synthetic weather: days must be positive, got {days!r}")
    if step_s <= 0 or (_DAY_S % step_s and step_s % _DAY_S):
        raise ConfigError(f"synthetic weather: step_s must divide a day, got {step_s}")
    if seed < 0:
        raise ConfigError(f"synthetic weather: seed must be >= 0, got {seed}")
    n = math.ceil(days * _DAY_S / step_s)
    t = start_s + step_s * np.arange(n, dtype=np.int64)
    # Evaluate at 1-minute resolution (or the step if coarser), then average to the step.
    sub = max(1, step_s // 60)
    sub_step = step_s / sub
    tt = (t[:, None] + sub_step * (np.arange(sub)[None, :] + 0.5)).ravel()
    day_index = np.floor(tt / _DAY_S).astype(np.int64)
    d0, d1 = int(day_index.min()) - 1, int(day_index.max()) + 2
    cloud_day, cloud_hour = _cloud_draws(seed, d0, d1, c)
    # daily cloud cover, interpolated between day centres; hourly variation between hour marks
    day_centres = (np.arange(d0, d1) + 0.5) * _DAY_S
    cover_day = np.interp(tt, day_centres, cloud_day)
    hour_marks = d0 * _DAY_S + 3600.0 * np.arange(cloud_hour.size)
    cover = np.clip(cover_day + np.interp(tt, hour_marks, cloud_hour), 0.0, 1.0)
    transmission = 1.0 - 0.75 * cover**c.cloud_exponent
    ghi = clear_sky_ghi(tt, c.latitude_deg, c.longitude_deg) * transmission
    # temperature
    rng = np.random.default_rng([seed, 1])
    phases = rng.uniform(0.0, 2.0 * np.pi, size=len(c.periods_days))
    amps = rng.uniform(0.5, 1.0, size=len(c.periods_days))
    amps *= c.synoptic_std_k * math.sqrt(2.0) / math.sqrt(float(np.sum(amps**2)))
    tday = tt / _DAY_S
    synoptic = np.zeros_like(tt)
    for period, phase, amp in zip(c.periods_days, phases, amps, strict=True):
        synoptic += amp * np.sin(2.0 * np.pi * tday / period + phase)
    doy = np.mod(tday, 365.2422)  # 0 on 1 January
    seasonal = c.mean_temperature_c + c.seasonal_amplitude_k * np.cos(
        2.0 * np.pi * (doy - c.warmest_day_of_year) / 365.2422
    )
    summer = 0.5 * (1.0 + np.cos(2.0 * np.pi * (doy - 172.0) / 365.2422))
    solar_h = np.mod(tday * 24.0 + c.longitude_deg / 15.0, 24.0)
    daily = c.daily_amplitude_k * (0.6 + 0.4 * summer) * (1.0 - 0.6 * cover_day) * np.cos(
        2.0 * np.pi * (solar_h - 15.0) / 24.0
    )
    clear_bonus = 3.0 * (c.mean_cloudiness - cover_day) * summer
    temp = seasonal + daily + synoptic + clear_bonus
    return WeatherSeries(t, temp.reshape(n, sub).mean(axis=1), ghi.reshape(n, sub).mean(axis=1),
                         step_s)


def _cloud_draws(
    seed: int, d0: int, d1: int, c: SyntheticClimate
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Daily cloud cover for days d0..d1-1 and hourly deviations, each from (seed, day)."""
    a = c.mean_cloudiness * c.cloud_beta_sum
    b = (1.0 - c.mean_cloudiness) * c.cloud_beta_sum
    daily = np.empty(d1 - d0)
    hourly = np.empty(24 * (d1 - d0))
    offset = 1 << 40  # SeedSequence entropy must be non-negative
    for k, day in enumerate(range(d0, d1)):
        rng = np.random.default_rng([seed, 2, day + offset])
        daily[k] = rng.beta(a, b)
        hourly[24 * k : 24 * (k + 1)] = rng.normal(0.0, c.hourly_cloud_std, size=24)
    return daily, hourly


# --------------------------------------------------------------------------------------------
# forecasts


def perfect_forecast(
    weather: WeatherSeries,
    t0_s: int,
    horizon_s: int,
    step_s: int = 1200,
    *,
    error: ForecastError | None = None,
    seed: int | np.random.Generator | None = None,
) -> WeatherForecast:
    """The true weather over (t0_s, t0_s + horizon_s], plus optional error.

    Temperature at every interval end, irradiance as the interval mean (the module's convention).

    Parameters
    ----------
    weather : WeatherSeries
        Must cover [t0_s, t0_s + ceil(horizon_s / step_s) * step_s).
    t0_s : int
        Forecast origin, UTC epoch seconds.
    horizon_s, step_s : int
        ``ceil(horizon_s / step_s)`` intervals of ``step_s`` seconds.
    error : ForecastError, optional
        Error model; none gives the true future.
    seed : int or numpy Generator, optional
        With an int the error is drawn from ``default_rng([seed, t0_s // 60])``: reproducible and
        different for every origin.
    """
    n = _horizon_steps(horizon_s, step_s)
    ghi = _irradiance_means(weather, t0_s, n, step_s)
    times = t0_s + step_s * np.arange(1, n + 1, dtype=np.int64)
    temp = temperature_at(weather, times)
    err = error or ForecastError()
    if err.temperature_std_k > 0.0 or err.irradiance_rel_std > 0.0:
        if isinstance(seed, np.random.Generator):
            rng = seed
        elif seed is None:
            rng = np.random.default_rng()
        else:
            rng = np.random.default_rng([int(seed), t0_s // 60 + (1 << 40)])
        temp = temp + _ar1(rng, n, err.temperature_std_k, err.temperature_ar, stationary=False)
        rel = _ar1(rng, n, err.irradiance_rel_std, err.irradiance_ar, stationary=True)
        ghi = ghi * np.maximum(0.0, 1.0 + rel)
    return WeatherForecast(times, temp, ghi, step_s)


def persistence_forecast(
    history: WeatherSeries, t0_s: int, horizon_s: int, step_s: int = 1200
) -> WeatherForecast:
    """A forecast from the past only: temperature held, irradiance as 24 hours earlier.

    Temperature: the latest value, that of the weather interval ending at ``t0_s``, held.
    Irradiance: the mean over the same interval one day earlier (two days earlier for leads beyond
    24 h), which keeps the daily cycle that a held value would lose.
    ``history`` must cover [t0_s - 24 h - step_s, t0_s) or the DataError says what is missing.
    """
    n = _horizon_steps(horizon_s, step_s)
    if not history.start_s < t0_s <= history.end_s:
        raise DataError(f"forecast needs weather up to {format_utc(t0_s)}; the series covers "
                        f"{format_utc(history.start_s)}..{format_utc(history.end_s)}")
    last_temp = history.ambient_temperature_c[(t0_s - 1 - history.start_s) // history.step_s]
    lags = _DAY_S * (1 + (np.arange(n) * step_s) // _DAY_S)
    ghi = np.empty(n)
    for k in range(n):
        start = t0_s + k * step_s - int(lags[k])
        ghi[k] = _irradiance_means(history, start, 1, step_s)[0]
    times = t0_s + step_s * np.arange(1, n + 1, dtype=np.int64)
    return WeatherForecast(times, np.full(n, float(last_temp)), ghi, step_s)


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


def _horizon_steps(horizon_s: int, step_s: int) -> int:
    if step_s <= 0 or horizon_s <= 0:
        raise ConfigError(f"forecast: horizon_s and step_s must be positive, got {horizon_s}, "
                          f"{step_s}")
    return -(-int(horizon_s) // int(step_s))


def _irradiance_means(
    weather: WeatherSeries, start_s: int, n: int, step_s: int
) -> NDArray[np.float64]:
    """Irradiance means over [start_s + k step_s, start_s + (k+1) step_s), k < n."""
    end_s = start_s + n * step_s
    if start_s < weather.start_s or end_s > weather.end_s:
        raise DataError(f"forecast needs weather over {format_utc(start_s)}..{format_utc(end_s)}; "
                        f"the series covers {format_utc(weather.start_s)}.."
                        f"{format_utc(weather.end_s)}")
    fine = math.gcd(weather.step_s, step_s, start_s - weather.start_s)
    lo = start_s - (start_s - weather.start_s) % weather.step_s
    hi = end_s + (-(end_s - weather.start_s)) % weather.step_s
    part = resample(weather.window(lo, hi), fine)
    i0 = (start_s - part.start_s) // fine
    m = step_s // fine
    ghi: NDArray[np.float64] = part.solar_irradiance_w_m2[i0 : i0 + n * m].reshape(n, m).mean(1)
    return ghi


def _ar1(
    rng: np.random.Generator, n: int, std: float, ar: float, *, stationary: bool
) -> NDArray[np.float64]:
    """AR(1) path of length n; stationary std ``std``, or growing from one innovation if not."""
    if std == 0.0:
        return np.zeros(n)
    sigma = std * math.sqrt(1.0 - ar * ar)
    w = rng.normal(0.0, sigma, size=n)
    w[0] = rng.normal(0.0, std if stationary else sigma)
    out = np.empty(n)
    acc = 0.0
    for k in range(n):
        acc = ar * acc + w[k]
        out[k] = acc
    return out


__all__: Sequence[str] = (
    "DUEBENDORF_LATITUDE_DEG",
    "DUEBENDORF_LONGITUDE_DEG",
    "ForecastError",
    "SyntheticClimate",
    "WeatherForecast",
    "WeatherSeries",
    "clear_sky_ghi",
    "format_utc",
    "parse_utc",
    "perfect_forecast",
    "persistence_forecast",
    "read_epw",
    "read_weather",
    "read_weather_csv",
    "resample",
    "solar_cos_zenith",
    "synthetic_weather",
    "temperature_at",
    "weather_for_period",
)
