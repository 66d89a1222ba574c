"""Weather files: CSV and EnergyPlus EPW readers, with the gap filling they share.

:func:`read_weather` returns series of the conventions of :mod:`models.weather.series`.

- CSV (``timestamp_utc, ambient_temperature_c, ghi_w_m2, ...``, as in the shared weather
  folder): a row's timestamp is the start of its interval (``label="start"``, the default) or
  its end (``label="end"``).
- EPW: 8 header lines, then hourly rows; hour ``h`` (1..24) ends an interval in local standard
  time, converted to UTC by the LOCATION line's offset. The interval's temperature is the mean of
  the dry-bulb samples (field 7) at its two ends, its irradiance the global horizontal radiation
  (field 14, Wh/m2 over the hour) in W/m2; 99.9 C and 9999 Wh/m2 are gaps. A typical year's rows
  are all placed in one year (the first row's, or ``year``).
- Negative irradiance (night-time sensor noise, down to -50 W/m2) is clipped to 0.

Gaps per column: up to ``max_interpolate_s`` (60 min) interpolated linearly (held at the ends);
up to ``max_gap_s`` (12 h) filled from the same time of day on the nearest day before (else
after) that has them, with a logged warning and their count; longer ones raise
:class:`~models.errors.DataError` naming the column and the first missing timestamp.
"""

from __future__ import annotations

import calendar
import csv
import logging
import math
from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from models.errors import ConfigError, DataError
from models.files import MAX_WEATHER_BYTES, FileTooLarge, check_regular, read_bounded
from models.gaps import fill_short_gaps, missing_runs
from models.timebase import format_utc, parse_iso, warn_naive
from models.weather.series import WeatherSeries

log = logging.getLogger(__name__)

_TEMPERATURE_RANGE_C = (-60.0, 60.0)
_IRRADIANCE_MIN_W_M2 = -50.0  # below: a broken record, not night-time noise
_IRRADIANCE_MAX_W_M2 = 2000.0
_DAY_S = 86400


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
        check_regular(path, MAX_WEATHER_BYTES)
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise DataError(f"weather file {path}: cannot open: {exc.strerror}") from exc
    except FileTooLarge as exc:
        raise DataError(f"weather file {path}: cannot open: {exc}") from None
    with handle:
        reader = csv.reader(handle)
        try:
            stamps, temps, ghis, naive = _read_csv_rows(path, reader)
        except UnicodeDecodeError as exc:
            raise DataError(
                f"weather file {path}: not a UTF-8 text file (undecodable byte at offset "
                f"{exc.start}); expected a weather CSV or EPW file"
            ) from None
        except csv.Error as exc:
            where = f"weather file {path}, line {reader.line_num}"
            raise DataError(f"{where}: not CSV ({exc})") from None
    if naive:
        warn_naive(f"weather file {path}", len(naive), naive[0][0], naive[0][1])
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


def _read_csv_rows(
    path: Path, reader: Any
) -> tuple[list[int], list[float], list[float], list[tuple[int, str]]]:
    """Timestamps, temperatures, irradiances and the (line, text) of timestamps without offset."""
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
    naive: list[tuple[int, str]] = []
    for line_no, row in enumerate(reader, start=2):
        if not row:
            continue
        if len(row) < len(header):
            raise DataError(
                f"weather file {path}, line {line_no}: expected {len(header)} fields, "
                f"got {len(row)}"
            )
        try:
            time_s, without_offset = parse_iso(row[i_t])
        except DataError as exc:
            raise DataError(
                f"weather file {path}, line {line_no}, column 'timestamp_utc': {exc}"
            ) from None
        stamps.append(math.floor(time_s))
        if without_offset:
            naive.append((line_no, row[i_t]))
        temps.append(_field(path, line_no, "ambient_temperature_c", row[i_temp]))
        ghis.append(_field(path, line_no, "ghi_w_m2", row[i_ghi]))
    return stamps, temps, ghis, naive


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
        raw = read_bounded(path, MAX_WEATHER_BYTES)
    except OSError as exc:
        raise DataError(f"weather file {path}: cannot open: {exc.strerror}") from exc
    except FileTooLarge as exc:
        raise DataError(f"weather file {path}: cannot open: {exc}") from None
    if b"\0" in raw:
        raise DataError(f"weather file {path}: a binary file (NUL bytes), not an EPW text file")
    # EPW files of several producers are Latin-1 in their header comments: replace, not refuse
    lines = raw.decode("utf-8", errors="replace").splitlines()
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
    """``values`` on the grid ``time_s`` with the gaps filled by the rules of the module
    docstring: short ones interpolated in time and held at the ends, longer ones from another
    day; DataError for a gap longer than ``max_gap_s`` or a column without values."""
    missing = np.isnan(values)
    if not missing.any():
        return values
    if missing.all():
        raise DataError(f"weather file {source}: column {name!r} has no values")
    out, short = fill_short_gaps(values, max_interpolate_s // step_s, edges="hold",
                                 positions=time_s)
    per_day = _DAY_S // step_s if _DAY_S % step_s == 0 else 0
    long_gaps = 0
    long_points = 0
    for a, b in missing_runs(out):
        length_s = (b - a) * step_s
        if length_s > max_gap_s or per_day == 0:
            raise DataError(
                f"weather file {source}: column {name!r} has a gap of {length_s / 3600:.1f} h "
                f"from {format_utc(int(time_s[a]))} (longer than max_gap_s={max_gap_s} s)"
            )
        long_gaps += 1
        long_points += b - a
        for i in range(a, b):
            out[i] = _same_time_other_day(values, missing, i, per_day, source, name, time_s)
    if long_gaps:
        log.warning("%s: column %r: %d gaps longer than %d s (%d values) filled from the same "
                    "time of day on a neighbouring day", source, name, long_gaps,
                    max_interpolate_s, long_points)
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


__all__: Sequence[str] = (
    "read_epw",
    "read_weather",
    "read_weather_csv",
)
