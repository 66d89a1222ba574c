"""The closed-loop figures of a backtest (``kpi.json``, docs/backtest-and-experiment.md) and
its tables.

The keys of :data:`KPI_KEYS`, from the minute series of the run (the room's true air temperature
at the end of every minute, the panel heat metered in every minute):

- ``comfort_violation_kh``: sum over minutes of max(0, T - T_max) + max(0, T_min - T), times
  1/60 h;
- ``max_violation_k``: the largest of those;
- ``cooling_energy_kwh`` / ``heating_energy_kwh``: the panel heat, minute by minute split by its
  sign (cooling counted positive);
- ``solve_time_ms``: p50, p95 and max over the cycles that solved (the decision step with the
  problem build, as ``serve`` measures it; null where nothing was solved);
- ``fallback_fraction``: the share of cycles not decided by the MPC (the oracle counts as an MPC;
  the thermostat controller is 1 by definition).

The breakdowns beside them are listed in docs/backtest-and-experiment.md ("Outputs").
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.backtest.loop import BacktestRun, CycleRecord, MinuteSeries

#: the main keys of kpi.json, in order (docs/backtest-and-experiment.md, Outputs)
KPI_KEYS = ("comfort_violation_kh", "max_violation_k", "cooling_energy_kwh", "heating_energy_kwh",
            "solve_time_ms", "fallback_fraction")
#: fallback kinds that mean the solver (or the decision step around it) failed
SOLVER_FALLBACKS = frozenset({"solver", "problem", "timeout", "error", "busy"})
MINUTE_H = 1.0 / 60.0


def excess_k(minutes: MinuteSeries, lower_c: NDArray[np.float64],
             upper_c: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(above, below): how far the room is above the upper and below the lower bound, K, (N,)."""
    above = np.maximum(0.0, minutes.room_c - upper_c)
    below = np.maximum(0.0, lower_c - minutes.room_c)
    return above, below


def percentiles_ms(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "max": None}
    arr = np.asarray(values, dtype=np.float64)
    return {"p50": round(float(np.percentile(arr, 50)), 3),
            "p95": round(float(np.percentile(arr, 95)), 3), "max": round(float(arr.max()), 3)}


def _figures(minutes: MinuteSeries, lower_c: NDArray[np.float64],
             upper_c: NDArray[np.float64]) -> dict[str, float]:
    above, below = excess_k(minutes, lower_c, upper_c)
    heat = minutes.heat_kwh
    return {
        "comfort_violation_kh": float(np.sum(above + below) * MINUTE_H),
        "max_violation_k": float(np.max(above + below, initial=0.0)),
        "cooling_energy_kwh": float(-np.sum(heat[heat < 0.0])) + 0.0,  # + 0.0: never -0.0
        "heating_energy_kwh": float(np.sum(heat[heat > 0.0])),
    }


def closed_loop_figures(run: BacktestRun) -> dict[str, Any]:
    """kpi.json: the main keys (:data:`KPI_KEYS`) first, then the breakdowns."""
    spec = run.spec
    band = spec.room.comfort_band(spec.timezone)
    m = run.minutes
    lower, upper = band.bounds(m.time_s)
    main = _figures(m, lower, upper)
    above, below = excess_k(m, lower, upper)
    cycles = run.cycles
    solved = [c.solve_ms for c in cycles if c.solve_ms is not None]
    kinds = Counter(c.kind for c in cycles if c.mode != "mpc")
    out: dict[str, Any] = {
        "comfort_violation_kh": round(main["comfort_violation_kh"], 4),
        "max_violation_k": round(main["max_violation_k"], 4),
        "cooling_energy_kwh": round(main["cooling_energy_kwh"], 4),
        "heating_energy_kwh": round(main["heating_energy_kwh"], 4),
        "solve_time_ms": percentiles_ms(solved),
        "fallback_fraction": round(sum(c.mode != "mpc" for c in cycles) / len(cycles), 4)
        if cycles else None,
        "upper_violation_kh": round(float(above.sum() * MINUTE_H), 4),
        "lower_violation_kh": round(float(below.sum() * MINUTE_H), 4),
        "violation_minutes": int(np.count_nonzero(above + below > 0.0)),
        "room_temperature_c": {"mean": round(float(m.room_c.mean()), 3),
                               "min": round(float(m.room_c.min()), 3),
                               "max": round(float(m.room_c.max()), 3)},
        "cycles": len(cycles),
        "fallbacks": dict(sorted(kinds.items())),
        "floor_cycles": sum(c.kind == "floor" for c in cycles),
        "solver_fallbacks": sum(n for k, n in kinds.items() if k in SOLVER_FALLBACKS),
        "degraded_cycles": sum(c.degraded is not None for c in cycles),
        "statuses": dict(sorted(Counter(c.status or "none" for c in cycles).items())),
        "solver_time_ms": percentiles_ms([c.solver_ms for c in cycles if c.solver_ms is not None]),
        "mean_duty": round(float(m.open_fraction.mean()), 4),
        "gateway": {
            "commanded_minutes_fraction": round(float(m.commanded.mean()), 4),
            "connection_lost_minutes": int(m.connection_lost.sum()),
            "blinds_open_minutes": int(m.blinds_open.sum()),
            "heating_minutes": int(m.heating.sum()),
            **{f"commands_{k}": v for k, v in vars(run.gateway).items()},
        },
        "rejected_inputs": run.rejected_inputs,
        "energy_check": {"metered_net_kwh": round(float(m.heat_kwh.sum()), 6),
                         "room_ledger_net_kwh": round(run.ledger_panel_kwh, 6)},
        "per_day": _per_day(m, lower, upper),
        "spec": spec.describe(),
        "horizon_step_periods": list(run.step_periods),
        "horizon": run.horizon,
        "wall_s": round(run.wall_s, 2),
    }
    return out


def _per_day(minutes: MinuteSeries, lower: NDArray[np.float64],
             upper: NDArray[np.float64]) -> list[dict[str, Any]]:
    days = (minutes.time_s - 1) // 86400  # a minute ending at midnight belongs to its day
    out = []
    for day in np.unique(days):
        mask = days == day
        part = MinuteSeries(*(getattr(minutes, c)[mask] for c in MinuteSeries.COLUMNS))
        figures = _figures(part, lower[mask], upper[mask])
        out.append({"date": datetime.fromtimestamp(int(day) * 86400, tz=UTC).date().isoformat(),
                    **{k: round(v, 4) for k, v in figures.items()}})
    return out


def write_outputs(run: BacktestRun, out_dir: Path, extra: dict[str, Any] | None = None) -> dict[
        str, Any]:
    """DIR/kpi.json, DIR/minutes.csv and DIR/cycles.csv; returns the kpi document."""
    out_dir.mkdir(parents=True, exist_ok=True)
    kpi = closed_loop_figures(run)
    if extra:
        kpi.update(extra)
    (out_dir / "kpi.json").write_text(json.dumps(kpi, indent=2, allow_nan=False) + "\n",
                                      encoding="utf-8")
    _write_minutes(run.minutes, out_dir / "minutes.csv")
    _write_cycles(run.cycles, out_dir / "cycles.csv")
    return kpi


def _write_minutes(minutes: MinuteSeries, path: Path) -> None:
    columns = [getattr(minutes, c).tolist() for c in MinuteSeries.COLUMNS]
    with path.open("w", encoding="utf-8", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(MinuteSeries.COLUMNS)
        for row in zip(*columns, strict=True):
            writer.writerow([_cell(v) for v in row])


def _write_cycles(cycles: tuple[CycleRecord, ...], path: Path) -> None:
    keys = ("time_s", "kind", "mode", "reason", "duty", "solve_ms", "solver_ms", "status",
            "degraded", "supply", "air_c", "mass_c", "neighbor_c", "u_kwh", "cost")
    with path.open("w", encoding="utf-8", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(keys)
        for c in cycles:
            row = [getattr(c, k) for k in keys]
            row[keys.index("u_kwh")] = " ".join(f"{u:.6g}" for u in c.u_kwh)
            writer.writerow([_cell(v) for v in row])


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.10g}"
    return str(value)


def read_minutes(path: Path) -> MinuteSeries:
    """The minute series of a run from its minutes.csv (as :func:`write_outputs` wrote it)."""
    with path.open(encoding="utf-8", newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        if tuple(header) != MinuteSeries.COLUMNS:
            raise ValueError(f"{path}: expected the columns {MinuteSeries.COLUMNS}, got {header}")
        rows = list(reader)
    columns = list(zip(*rows, strict=True)) if rows else [() for _ in header]
    values: list[Any] = []
    for name, column in zip(MinuteSeries.COLUMNS, columns, strict=True):
        if name == "time_s":
            values.append(np.array([int(v) for v in column], dtype=np.int64))
        elif name in ("commanded", "connection_lost", "blinds_open", "heating"):
            values.append(np.array([v == "1" for v in column], dtype=np.bool_))
        else:
            values.append(np.array([float(v) for v in column], dtype=np.float64))
    return MinuteSeries(*values)
