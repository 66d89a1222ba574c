"""Reading the measurement table and resampling it to the 20-minute base grid.

The measurement table is a CSV file with a header and the columns ``timestamp`` (ISO 8601, UTC,
the *end* of the row's interval), ``room_temperature``, ``neighbor_temperature``,
``ambient_temperature`` (C, at the timestamp), ``solar_irradiance`` (W/m2, global horizontal,
mean over the interval) and ``heat_energy`` (kWh delivered by the panels in the interval, < 0
cooling), one row per interval of 1 minute or more. Other columns are ignored; an empty cell,
``nan`` or ``NA`` is missing. Every error names the file, the column and the line (header: 1).

Row i covers ``(t_i - d_i, t_i]``, ``d_i`` the spacing to the previous row; a spacing above 1.5
nominal (median) intervals is a gap, and the row then covers one nominal interval (heat is never
spread over time that was not metered); the first row covers one nominal interval.

Resampling (``BaseGrid``, ``models.icnn.features``): temperatures at the grid instants, linear
between neighbouring rows and across gaps up to ``max_gap_minutes`` (counted as filled), NaN
beyond; irradiance the overlap-weighted mean over ``(t_j, t_{j+1}]`` (missing where less than
half covered; interior runs up to ``max_gap_minutes`` filled by
:func:`models.gaps.fill_short_gaps`, edges ``"leave"``, counted); heat the sum over
``(t_j, t_{j+1}]``, each row's energy spread uniformly over its interval, NaN where any part is
uncovered, never filled (``models.icnn.features.training_samples`` drops what needs it).
"""

from __future__ import annotations

import csv
import difflib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.errors import DataError, quoted
from models.files import MAX_TABLE_BYTES, FileTooLarge, check_regular
from models.gaps import fill_short_gaps
from models.icnn.features import BaseGrid
from models.signals import SENSOR_NAMES, TIMESTAMP
from models.timebase import BASE_PERIOD_S, format_utc, parse_iso, warn_naive

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
_Reader = Any  # csv.reader objects have no public type

VALUE_COLUMNS: tuple[str, ...] = SENSOR_NAMES
COLUMNS: tuple[str, ...] = (TIMESTAMP, *VALUE_COLUMNS)
TEMPERATURE_COLUMNS: tuple[str, ...] = VALUE_COLUMNS[:3]
TEMPERATURE_FIELDS: tuple[str, ...] = (
    "room_temperature_c",
    "neighbor_temperature_c",
    "ambient_temperature_c",
)
MISSING_TOKENS = frozenset({"", "nan", "NaN", "NAN", "NA", "N/A", "null", "None"})

#: Plausibility limits; beyond them a unit is wrong (Kelvin for C, Wh for kWh, ...).
TEMPERATURE_RANGE_C = (-60.0, 100.0)
IRRADIANCE_RANGE_W_M2 = (-50.0, 2000.0)
#: |heat| per hour of interval, kWh/h: far above what the panels of one room deliver.
MAX_HEAT_RATE_KWH_PER_H = 50.0
MIN_INTERVAL_S = 60.0
GAP_FACTOR = 1.5


@dataclass(frozen=True)
class MeasurementTable:
    """The rows of a measurement table, validated when constructed; NaN marks a missing value.

    time_s : shape (n,), UTC epoch seconds of the end of each row's interval, increasing
    room_temperature_c, neighbor_temperature_c, ambient_temperature_c : shape (n,), C
    solar_irradiance_w_m2 : shape (n,), W/m2, mean over the row's interval
    heat_energy_kwh : shape (n,), kWh in the row's interval (< 0 cooling)
    line : shape (n,), line number of each row in the source (for messages)
    source : name of the source (file path) used in messages
    """

    time_s: Array
    room_temperature_c: Array
    neighbor_temperature_c: Array
    ambient_temperature_c: Array
    solar_irradiance_w_m2: Array
    heat_energy_kwh: Array
    line: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    source: str = "measurement table"

    def __post_init__(self) -> None:
        n = self.time_s.shape[0]
        if self.line.shape != (n,):
            object.__setattr__(self, "line", np.arange(2, n + 2, dtype=np.int64))
        for name in self._value_fields():
            if getattr(self, name).shape != (n,):
                raise DataError(
                    f"{self.source}: {name}: expected shape ({n},), got {getattr(self, name).shape}"
                )
        if n < 2:
            raise DataError(f"{self.source}: needs at least 2 rows, got {n}")
        self._check_time()
        self._check_plausible()

    @staticmethod
    def _value_fields() -> tuple[str, ...]:
        return (*TEMPERATURE_FIELDS, "solar_irradiance_w_m2", "heat_energy_kwh")

    def _where(self, i: int, column: str) -> str:
        return f"{self.source}, line {int(self.line[i])}, column {column!r}"

    def _check_time(self) -> None:
        if not np.all(np.isfinite(self.time_s)):
            i = int(np.flatnonzero(~np.isfinite(self.time_s))[0])
            raise DataError(f"{self._where(i, TIMESTAMP)}: missing timestamp")
        d = np.diff(self.time_s)
        bad = np.flatnonzero(d <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            kind = "duplicates" if d[i - 1] == 0 else "is earlier than"
            raise DataError(
                f"{self._where(i, TIMESTAMP)}: {format_utc(self.time_s[i])} {kind} "
                f"the previous row's "
                f"{format_utc(self.time_s[i - 1])} (timestamps must increase)"
            )
        short = np.flatnonzero(d < MIN_INTERVAL_S)
        if short.size:
            i = int(short[0]) + 1
            raise DataError(
                f"{self._where(i, TIMESTAMP)}: {d[i - 1]:g} s after the previous row; rows must "
                f"be intervals of at least {MIN_INTERVAL_S:g} s"
            )

    def _check_plausible(self) -> None:
        columns = dict(
            zip(VALUE_COLUMNS, (getattr(self, f) for f in self._value_fields()), strict=True)
        )
        for name in TEMPERATURE_COLUMNS:
            lo, hi = TEMPERATURE_RANGE_C
            values = columns[name]
            bad = np.flatnonzero((values < lo) | (values > hi))
            if bad.size:
                i = int(bad[0])
                hint = " (Kelvin instead of Celsius?)" if values[i] > 200.0 else ""
                raise DataError(
                    f"{self._where(i, name)}: {values[i]:g} C is outside the plausible range "
                    f"[{lo:g}, {hi:g}] C{hint}"
                )
        lo, hi = IRRADIANCE_RANGE_W_M2
        values = columns["solar_irradiance"]
        bad = np.flatnonzero((values < lo) | (values > hi))
        if bad.size:
            i = int(bad[0])
            raise DataError(
                f"{self._where(i, 'solar_irradiance')}: {values[i]:g} W/m2 is outside the "
                f"plausible range [{lo:g}, {hi:g}] W/m2 (global horizontal irradiance)"
            )
        hours = self.coverage_s() / 3600.0
        rate = np.abs(columns["heat_energy"]) / hours
        bad = np.flatnonzero(rate > MAX_HEAT_RATE_KWH_PER_H)
        if bad.size:
            i = int(bad[0])
            raise DataError(
                f"{self._where(i, 'heat_energy')}: {columns['heat_energy'][i]:g} kWh in "
                f"{hours[i] * 60:g} min is {rate[i]:g} kWh/h, above the plausible "
                f"{MAX_HEAT_RATE_KWH_PER_H:g} kWh/h for one room (Wh instead of kWh?)"
            )

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def nominal_interval_s(self) -> float:
        """Median spacing of the rows, seconds."""
        return float(np.median(np.diff(self.time_s)))

    def coverage_s(self) -> Array:
        """Length of the interval each row covers, seconds, shape (n,)."""
        nominal = self.nominal_interval_s
        d = np.diff(self.time_s, prepend=self.time_s[0] - nominal)
        return np.where(d > GAP_FACTOR * nominal, nominal, d)


@dataclass(frozen=True)
class DatasetSummary:
    """What reading and resampling did (rows, grid points, gaps filled, values missing)."""

    source: str
    rows_read: int
    first_timestamp: str
    last_timestamp: str
    nominal_interval_s: float
    row_gaps: int
    grid_points: int
    grid_start: str
    grid_end: str
    filled: dict[str, int]
    missing: dict[str, int]

    def to_dict(self) -> dict[str, object]:
        return {
            "source": self.source,
            "rows_read": self.rows_read,
            "first_timestamp": self.first_timestamp,
            "last_timestamp": self.last_timestamp,
            "nominal_interval_s": self.nominal_interval_s,
            "row_gaps": self.row_gaps,
            "grid_points": self.grid_points,
            "grid_start": self.grid_start,
            "grid_end": self.grid_end,
            "filled": dict(self.filled),
            "missing": dict(self.missing),
        }


@dataclass(frozen=True)
class GridData:
    """A measurement table on the base grid, and how it got there."""

    grid: BaseGrid
    summary: DatasetSummary


def _match_columns(header: Sequence[str], source: str) -> dict[str, int]:
    names = [h.strip() for h in header]
    position: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in COLUMNS:
            if name in position:
                raise DataError(f"{source}, line 1: column {name!r} appears twice")
            position[name] = i
    missing = [c for c in COLUMNS if c not in position]
    if missing:
        extra = [n for n in names if n not in COLUMNS]
        hints = []
        for c in missing:
            near = difflib.get_close_matches(c, extra, n=1, cutoff=0.6)
            hints.append(f"{c!r}" + (f" (found {near[0]!r}: misnamed?)" if near else ""))
        raise DataError(
            f"{source}, line 1: missing column {', '.join(hints)}; expected columns "
            f"{', '.join(COLUMNS)}"
        )
    return position


def _numbers(cells: list[str], column: str, lines: list[int], source: str) -> Array:
    out = np.empty(len(cells))
    for k, cell in enumerate(cells):
        text = cell.strip()
        if text in MISSING_TOKENS:
            out[k] = np.nan
            continue
        try:
            value = float(text)
        except ValueError:
            raise DataError(
                f"{source}, line {lines[k]}, column {column!r}: {quoted(cell)} is not a number"
            ) from None
        if math.isinf(value):
            raise DataError(
                f"{source}, line {lines[k]}, column {column!r}: {quoted(cell)} is infinite")
        out[k] = value
    return out


def _read_cells(reader: _Reader, source: str) -> tuple[dict[str, list[str]], list[int]]:
    """The cells of every data row by column, and the row's line numbers."""
    header = next(reader, None)
    if header is None:
        raise DataError(f"{source}: empty file (expected a header line)")
    position = _match_columns(header, source)
    width = max(position.values()) + 1
    cells: dict[str, list[str]] = {c: [] for c in COLUMNS}
    lines: list[int] = []
    for row in reader:
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < width:
            absent = next(c for c in COLUMNS if position[c] >= len(row))
            raise DataError(
                f"{source}, line {reader.line_num}, column {absent!r}: missing (the row has "
                f"{len(row)} fields, the header {len(header)})"
            )
        for c, i in position.items():
            cells[c].append(row[i])
        lines.append(reader.line_num)
    return cells, lines


def read_measurement_table(path: str | Path) -> MeasurementTable:
    """Read and validate a measurement table CSV (see the module docstring).

    Raises DataError naming the file, line and column: missing or misnamed columns, a short row, an
    unparseable, repeated or decreasing timestamp, a non-numeric cell, an implausible value; a file
    that is not UTF-8 text (a binary file) or not CSV. Timestamps without a UTC offset are read as
    UTC, and their count is logged as a warning.
    """
    source = str(path)
    try:
        check_regular(path, MAX_TABLE_BYTES)
        handle = open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise DataError(f"{source}: cannot open ({exc.strerror})") from exc
    except FileTooLarge as exc:
        raise DataError(f"{source}: cannot open ({exc})") from None
    with handle:
        reader = csv.reader(handle)
        try:
            cells, lines = _read_cells(reader, source)
        except UnicodeDecodeError as exc:
            raise DataError(
                f"{source}: not a UTF-8 text file (undecodable byte at offset {exc.start}); "
                "expected a CSV measurement table"
            ) from None
        except csv.Error as exc:
            raise DataError(
                f"{source}, line {reader.line_num}: not a CSV measurement table ({exc})"
            ) from None
    times = np.empty(len(lines))
    naive: list[int] = []  # rows whose timestamp has no UTC offset
    for k, text in enumerate(cells[TIMESTAMP]):
        try:
            times[k], without_offset = parse_iso(text)
        except DataError:
            raise DataError(
                f"{source}, line {lines[k]}, column {TIMESTAMP!r}: {quoted(text)} is not an "
                "ISO 8601 timestamp (e.g. 2026-07-01T12:00:00Z)"
            ) from None
        if without_offset:
            naive.append(k)
    if naive:
        warn_naive(source, len(naive), lines[naive[0]], cells[TIMESTAMP][naive[0]])
    values = {c: _numbers(cells[c], c, lines, source) for c in VALUE_COLUMNS}
    return MeasurementTable(
        time_s=times,
        room_temperature_c=values["room_temperature"],
        neighbor_temperature_c=values["neighbor_temperature"],
        ambient_temperature_c=values["ambient_temperature"],
        solar_irradiance_w_m2=values["solar_irradiance"],
        heat_energy_kwh=values["heat_energy"],
        line=np.asarray(lines, dtype=np.int64),
        source=source,
    )


def _point_values(
    time_s: Array, values: Array, grid_t: Array, nominal_s: float, max_gap_s: float
) -> tuple[Array, int]:
    """Values at grid instants by linear interpolation between finite neighbouring rows.

    Returns the values (NaN where the bracketing rows are more than ``max(max_gap_s, 1.5 *
    nominal)`` apart or missing) and the number of grid points filled across a gap.
    """
    ok = np.isfinite(values)
    t, v = time_s[ok], values[ok]
    out = np.full(grid_t.shape, np.nan)
    if t.size == 0:
        return out, 0
    right = np.searchsorted(t, grid_t, side="left")
    exact = (right < t.size) & (t[np.minimum(right, t.size - 1)] == grid_t)
    out[exact] = v[right[exact]]
    inner = ~exact & (right > 0) & (right < t.size)
    lo, hi = right[inner] - 1, right[inner]
    span = t[hi] - t[lo]
    allowed = np.maximum(max_gap_s, GAP_FACTOR * nominal_s)
    usable = span <= allowed
    w = (grid_t[inner] - t[lo]) / span
    interp = v[lo] + w * (v[hi] - v[lo])
    out[np.flatnonzero(inner)[usable]] = interp[usable]
    filled = int(np.count_nonzero(usable & (span > GAP_FACTOR * nominal_s)))
    return out, filled


def _interval_integrals(
    starts: Array, ends: Array, amounts: Array, grid_t: Array
) -> tuple[Array, Array]:
    """Integral of piecewise-uniform amounts over each grid interval, and its covered seconds.

    Row k spreads ``amounts[k]`` uniformly over ``(starts[k], ends[k]]`` (rows disjoint,
    increasing); rows with a NaN amount cover nothing. Returns two arrays of shape
    (len(grid_t) - 1,).
    """
    ok = np.isfinite(amounts)
    a, b, q = starts[ok], ends[ok], amounts[ok]
    if a.size == 0:
        z = np.zeros(grid_t.size - 1)
        return z, z.copy()
    knots = np.empty(2 * a.size)
    knots[0::2], knots[1::2] = a, b
    cum_q = np.empty_like(knots)
    cum_c = np.empty_like(knots)
    before_q = np.concatenate([[0.0], np.cumsum(q)[:-1]])
    before_c = np.concatenate([[0.0], np.cumsum(b - a)[:-1]])
    cum_q[0::2], cum_q[1::2] = before_q, before_q + q
    cum_c[0::2], cum_c[1::2] = before_c, before_c + (b - a)
    fq = np.interp(grid_t, knots, cum_q)
    fc = np.interp(grid_t, knots, cum_c)
    return np.diff(fq), np.diff(fc)


def to_base_grid(table: MeasurementTable, max_gap_minutes: float = 60.0) -> GridData:
    """Resample a measurement table to the 20-minute base grid (see the module docstring)."""
    if not (max_gap_minutes >= 0):
        raise ValueError(f"max_gap_minutes must be >= 0, got {max_gap_minutes}")
    max_gap_s = 60.0 * float(max_gap_minutes)
    nominal = table.nominal_interval_s
    coverage = table.coverage_s()
    starts = table.time_s - coverage
    first = math.ceil(starts[0] / BASE_PERIOD_S) * BASE_PERIOD_S
    last = math.floor(table.time_s[-1] / BASE_PERIOD_S) * BASE_PERIOD_S
    if last <= first:
        raise DataError(
            f"{table.source}: the rows span {format_utc(starts[0])}.."
            f"{format_utc(table.time_s[-1])}, less "
            f"than one {BASE_PERIOD_S // 60}-minute grid interval"
        )
    n = (last - first) // BASE_PERIOD_S + 1
    grid_t = first + BASE_PERIOD_S * np.arange(n, dtype=np.float64)
    # interval signals live on (t_j, t_{j+1}]; the last grid instant has no complete interval
    edges = np.append(grid_t, grid_t[-1] + BASE_PERIOD_S)
    filled: dict[str, int] = {}
    temps: dict[str, Array] = {}
    for column, name in zip(TEMPERATURE_COLUMNS, TEMPERATURE_FIELDS, strict=True):
        temps[column], filled[column] = _point_values(
            table.time_s, getattr(table, name), grid_t, nominal, max_gap_s
        )
    full = BASE_PERIOD_S * (1.0 - 1e-9)
    solar_int, solar_cov = _interval_integrals(
        starts, table.time_s, table.solar_irradiance_w_m2 * coverage, edges
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        solar = np.where(solar_cov >= 0.5 * BASE_PERIOD_S, solar_int / solar_cov, np.nan)
    solar, filled["solar_irradiance"] = fill_short_gaps(
        solar, int(max_gap_s // BASE_PERIOD_S), edges="leave"
    )
    heat_int, heat_cov = _interval_integrals(starts, table.time_s, table.heat_energy_kwh, edges)
    heat = np.where(heat_cov >= full, heat_int, np.nan)
    filled["heat_energy"] = 0
    grid = BaseGrid(
        start_s=int(first),
        room_temperature_c=temps["room_temperature"],
        neighbor_temperature_c=temps["neighbor_temperature"],
        ambient_temperature_c=temps["ambient_temperature"],
        solar_irradiance_w_m2=solar,
        heat_energy_kwh=heat,
    )
    missing = {
        "room_temperature": int(np.count_nonzero(np.isnan(grid.room_temperature_c))),
        "neighbor_temperature": int(np.count_nonzero(np.isnan(grid.neighbor_temperature_c))),
        "ambient_temperature": int(np.count_nonzero(np.isnan(grid.ambient_temperature_c))),
        "solar_irradiance": int(np.count_nonzero(np.isnan(solar))),
        "heat_energy": int(np.count_nonzero(np.isnan(heat))),
    }
    d = np.diff(table.time_s)
    summary = DatasetSummary(
        source=table.source,
        rows_read=len(table),
        first_timestamp=format_utc(table.time_s[0]),
        last_timestamp=format_utc(table.time_s[-1]),
        nominal_interval_s=nominal,
        row_gaps=int(np.count_nonzero(d > GAP_FACTOR * nominal)),
        grid_points=int(n),
        grid_start=format_utc(first),
        grid_end=format_utc(last),
        filled=filled,
        missing=missing,
    )
    if any(missing.values()):
        log.debug("%s: grid values missing after resampling: %s", table.source, missing)
    return GridData(grid=grid, summary=summary)


def load_base_grid(path: str | Path, max_gap_minutes: float = 60.0) -> GridData:
    """``read_measurement_table`` then ``to_base_grid``."""
    return to_base_grid(read_measurement_table(path), max_gap_minutes=max_gap_minutes)
