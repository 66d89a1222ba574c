"""The exact solver on a population of rooms: its figures where they have to hold in general.

For every room of ``models.room.population``: simulate its measurement table, train the paper's
two PICNNs on it ("mpc", 20 and 180 minutes, Table 1, the last quarter held out as ``train``
does), and take states in each season the data cover, half of them where the band binds without
heat (``solver_benchmark.select_cases``). On each problem the default solver, COBYLA and the
brute-force check (``brute_force``) run; a record keeps costs, statuses, times (problem build
included), the case type and the certificate's gap. ``summarise`` turns the records into the
figures: how often and by how much the default solver is worse than COBYLA or the brute force
(the claim: never by more than 1e-6 relative + 1e-9 absolute), whether the brute force confirms
every "optimal", the speed-up over COBYLA, and times by case type.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.control.comfort import ComfortBand
from models.control.horizon import build_horizon, capacity_from_data
from models.control.mpc import MPCProblem, MPCSettings, SolveStatus
from models.control.solver_benchmark import case_type, select_cases
from models.control.solvers import DEFAULT_SOLVER, solve
from models.control.solvers.brute_force import brute_force
from models.errors import ConfigError
from models.icnn import features as ft
from models.icnn import training
from models.icnn.dataset import load_base_grid
from models.icnn.features import BaseGrid
from models.icnn.network import ICNN
from models.icnn.rollout import Horizon, RolloutWindow
from models.room.population import PopulationRoom
from models.room.simdata import SimulationConfig, simulate, weather_for_simulation
from models.room.simdata import write_measurement_csv as write_table
from models.timebase import parse_utc

#: The claim: never worse than a reference by more than this (relative, absolute).
WORSE_REL = 1e-6
WORSE_ABS = 1e-9

#: A case's record and a room's result: JSON documents (written, and read back to resume).
Record = dict[str, Any]


def worse(cost: float, reference: float) -> bool:
    """True if ``cost`` exceeds ``reference`` by more than the claim allows."""
    return bool(cost > reference + WORSE_REL * abs(reference) + WORSE_ABS)


def room_grid(room: PopulationRoom, weather_dir: str | Path, table: Path) -> BaseGrid:
    """Simulate the room's measurement table into ``table`` (CSV) and read it back on the grid."""
    config = SimulationConfig(start_s=parse_utc(room.start), days=room.days, seed=room.seed)
    weather, _ = weather_for_simulation(
        room.weather_path(weather_dir), config.start_s, config.end_s, config.seed
    )
    table.parent.mkdir(parents=True, exist_ok=True)
    write_table(simulate(weather, config, room.params), table)
    return load_base_grid(table).grid


def train_room(
    grid: BaseGrid, seed: int, epochs: dict[int, int] | None = None
) -> dict[int, tuple[ICNN, Record]]:
    """The 20- and 180-minute picnn-mpc of ``grid`` and their validation metrics."""
    train_mask, val_mask = training.time_split(len(grid), 0.25)
    out = {}
    for minutes in (20, 180):
        samples = ft.training_samples(grid, minutes)
        result = training.fit(
            samples,
            "picnn",
            "mpc",
            epochs=None if epochs is None else epochs[minutes],
            seed=seed,
            rows=training.rows_inside(samples, train_mask),
            validation=(grid, val_mask),
        )
        out[minutes] = (result.icnn, dict(result.metrics))
    return out


@dataclass(frozen=True)
class RoomCase:
    """One problem of the population: where it comes from and how to build it."""

    room: str
    mode: str
    start_index: int
    binding: bool
    settings: MPCSettings


def room_cases(
    room: PopulationRoom, grid: BaseGrid, horizon: Horizon, states: int, seed: int
) -> list[RoomCase]:
    """``states`` cases, split over the modes the room's data hold energy for."""
    modes = []
    for mode in ("cooling", "heating"):
        try:
            capacity = capacity_from_data(grid.heat_energy_kwh, mode)
        except ConfigError:
            continue
        modes.append(MPCSettings(mode=mode, max_heat_kwh=capacity, time_limit_s=10.0))
    cases: list[RoomCase] = []
    for k, settings in enumerate(modes):
        count = states // len(modes) + (1 if k < states % len(modes) else 0)
        try:
            chosen = select_cases(grid, horizon, ComfortBand(), settings, count, seed + k)
        except ValueError:
            continue
        cases += [RoomCase(room.name, settings.mode, c.start_index, c.binding, settings)
                  for c in chosen]  # fmt: skip
    return cases


def build(grid: BaseGrid, horizon: Horizon, case: RoomCase) -> MPCProblem:
    window = RolloutWindow.from_grid(grid, horizon, np.array([case.start_index]))
    return MPCProblem.build(horizon, window, ComfortBand(), case.settings)


def reference_costs(
    grid: BaseGrid, horizon: Horizon, case: RoomCase, *, brute_samples: int, with_cobyla: bool
) -> Record:
    """COBYLA's answer (cost, status, time incl. build) and the brute force's cost and time."""
    out: Record = {}
    if with_cobyla:
        begin = time.perf_counter()
        baseline = solve(build(grid, horizon, case), "cobyla")
        out["cobyla"] = {
            "cost": baseline.cost,
            "status": str(baseline.status),
            "time_ms": (time.perf_counter() - begin) * 1e3,
        }
    check = brute_force(build(grid, horizon, case), samples=brute_samples)
    out["brute_force"] = {"cost": check.cost, "time_ms": check.solve_time_s * 1e3}
    return out


def check_case(
    grid: BaseGrid, horizon: Horizon, case: RoomCase, references: Record,
    solver: str = DEFAULT_SOLVER,
) -> Record:  # fmt: skip
    """The solver on one case, judged against ``reference_costs``: the record of the claims."""
    begin = time.perf_counter()
    problem = build(grid, horizon, case)
    sol = solve(problem, solver)
    solver_ms = (time.perf_counter() - begin) * 1e3
    record: Record = {
        "room": case.room,
        "mode": case.mode,
        "start_index": case.start_index,
        "binding": case.binding,
        "case_type": case_type(problem, sol),
        "cost": sol.cost,
        "status": str(sol.status),
        "message": sol.message,
        "time_ms": solver_ms,
        "gap": None if sol.certificate is None else float(sol.certificate.gap),
        "u_kwh": [float(v) for v in sol.u_kwh],
        **references,
    }
    if "cobyla" in references:
        record["worse_than_cobyla"] = worse(sol.cost, references["cobyla"]["cost"])
    brute = references["brute_force"]["cost"]
    record["worse_than_brute_force"] = worse(sol.cost, brute)
    record["optimal_confirmed"] = (
        None if sol.status != SolveStatus.OPTIMAL else not worse(sol.cost, brute)
    )
    return record


def run_room(
    room: PopulationRoom,
    weather_dir: str | Path,
    workdir: Path,
    states: int,
    *,
    epochs: dict[int, int] | None = None,
    brute_samples: int = 20000,
    with_cobyla: bool = True,
    solver: str = DEFAULT_SOLVER,
    retime_every: int = 0,
    progress: Callable[[str], None] | None = None,
) -> Record:
    """Simulate, train and check one room: its description, metrics and case records.

    With ``retime_every = k`` every k-th case times the solver and COBYLA again back to back
    (``record["same_run"]``), for a speed-up under one machine load. ``workdir`` keeps what does
    not depend on the solver (table, models, COBYLA's and the brute force's answers), so a second
    run re-checks a changed solver on the same problems.
    """
    from models.icnn import artifact

    say = progress or (lambda _: None)
    started = time.perf_counter()
    workdir.mkdir(parents=True, exist_ok=True)
    table = workdir / f"{room.name}.csv"
    grid = load_base_grid(table).grid if table.is_file() else room_grid(room, weather_dir, table)
    say(f"{room.name}: {room.days:g} days of data ({time.perf_counter() - started:.0f} s)")
    paths = {m: workdir / f"{room.name}_m{m}.json" for m in (20, 180)}
    trained: dict[int, tuple[ICNN, Record]]
    if all(path.is_file() for path in paths.values()):
        loaded = {m: artifact.load(path) for m, path in paths.items()}
        trained = {
            m: (item.icnn, dict(item.metadata.metrics))
            for m, item in loaded.items()
            if isinstance(item.icnn, ICNN)  # the paper's networks were saved here
        }
    else:
        trained = train_room(grid, room.seed, epochs)
        for m, (net, metrics) in trained.items():
            artifact.save(paths[m], net, artifact.ModelMetadata(training={}, metrics=metrics))
    horizon = build_horizon({m: net for m, (net, _) in trained.items()})
    say(f"{room.name}: models ready ({time.perf_counter() - started:.0f} s)")
    cases = room_cases(room, grid, horizon, states, room.seed)
    cache = workdir / f"{room.name}_references.json"
    known: dict[str, Record] = json.loads(cache.read_text()) if cache.is_file() else {}
    records = []
    for i, case in enumerate(cases):
        key = f"{case.mode}:{case.start_index}"
        if key not in known or ("cobyla" not in known[key] and with_cobyla):
            known[key] = reference_costs(
                grid, horizon, case, brute_samples=brute_samples, with_cobyla=with_cobyla
            )
            cache.write_text(json.dumps(known, allow_nan=False))
        record = check_case(grid, horizon, case, known[key], solver)
        if retime_every and i % retime_every == 0:
            record["same_run"] = {name: _timed(grid, horizon, case, name)
                                  for name in (solver, "cobyla")}  # fmt: skip
        records.append(record)
        if (i + 1) % 10 == 0 or i + 1 == len(cases):
            say(f"{room.name}: {i + 1}/{len(cases)} cases ({time.perf_counter() - started:.0f} s)")
    return {
        "room": room.describe(),
        "metrics_k2": {str(m): metrics for m, (_, metrics) in trained.items()},
        "cases": records,
        "seconds": time.perf_counter() - started,
    }


def _timed(grid: BaseGrid, horizon: Horizon, case: RoomCase, solver: str) -> float:
    """Milliseconds to build the case's problem and solve it."""
    begin = time.perf_counter()
    solve(build(grid, horizon, case), solver)
    return (time.perf_counter() - begin) * 1e3


def _percentiles(values: NDArray[np.float64]) -> dict[str, float | int]:
    if values.size == 0:
        return {"cases": 0}
    return {
        "cases": int(values.size),
        "median_ms": float(np.median(values)),
        "p95_ms": float(np.percentile(values, 95)),
        "max_ms": float(values.max()),
    }


def summarise(rooms: Sequence[Record]) -> Record:
    """The population's figures from ``run_room`` results (see the module docstring)."""
    records = [r for room in rooms for r in room["cases"]]
    times = np.array([r["time_ms"] for r in records], dtype=np.float64)
    kinds = [str(r["case_type"]) for r in records]
    by_type = {
        k: _percentiles(times[np.array([x == k for x in kinds])]) for k in sorted(set(kinds))
    }
    statuses: dict[str, int] = {}
    for r in records:
        statuses[str(r["status"])] = statuses.get(str(r["status"]), 0) + 1
    doc: Record = {
        "rooms": len(rooms),
        "problems": len(records),
        "modes": {m: sum(r["mode"] == m for r in records) for m in ("cooling", "heating")},
        "binding": int(sum(bool(r["binding"]) for r in records)),
        "statuses": statuses,
        "claim": {"worse_rel": WORSE_REL, "worse_abs": WORSE_ABS},
        "worse_than_brute_force": [_where(r) for r in records if r["worse_than_brute_force"]],
        "optimal_not_confirmed": [_where(r) for r in records if r["optimal_confirmed"] is False],
        "optimal_confirmed": int(sum(r["optimal_confirmed"] is True for r in records)),
        "times_ms": {"all": _percentiles(times), **by_type},
    }
    gaps = [float(r["gap"]) for r in records if r["gap"] is not None]
    doc["max_certified_gap"] = max(gaps) if gaps else None
    with_baseline = [r for r in records if "cobyla" in r]
    if with_baseline:
        cobyla = np.array([r["cobyla"]["time_ms"] for r in with_baseline])
        mine = np.array([r["time_ms"] for r in with_baseline], dtype=np.float64)
        doc["worse_than_cobyla"] = [_where(r) for r in with_baseline if r["worse_than_cobyla"]]
        doc["cobyla_times_ms"] = _percentiles(cobyla)
        doc["median_speedup_vs_cobyla"] = float(np.median(cobyla) / np.median(mine))
        ratio = cobyla / mine
        doc["per_case_speedup_vs_cobyla"] = {
            "median": float(np.median(ratio)),
            "p5": float(np.percentile(ratio, 5)),
        }
        doc["max_gap_vs_cobyla"] = _max_gap(with_baseline, "cobyla")
    retimed = [r["same_run"] for r in records if "same_run" in r]
    if retimed:
        solver_name = next(k for k in retimed[0] if k != "cobyla")
        ours = np.array([t[solver_name] for t in retimed])
        theirs = np.array([t["cobyla"] for t in retimed])
        doc["same_run"] = {
            "cases": len(retimed),
            "median_ms": float(np.median(ours)),
            "cobyla_median_ms": float(np.median(theirs)),
            "median_speedup_vs_cobyla": float(np.median(theirs) / np.median(ours)),
        }
    doc["max_gap_vs_brute_force"] = _max_gap(records, "brute_force")
    return doc


def _where(record: Record) -> Record:
    keys = ("room", "mode", "start_index", "case_type", "status", "cost")
    out = {k: record[k] for k in keys}
    out["brute_force"] = record["brute_force"]["cost"]
    if "cobyla" in record:
        out["cobyla"] = record["cobyla"]["cost"]
    return out


def _max_gap(records: Sequence[Record], reference: str) -> dict[str, float]:
    """Largest amounts by which the default solver's cost exceeds the reference's."""
    mine = np.array([float(r["cost"]) for r in records])
    ref = np.array([float(r[reference]["cost"]) for r in records])
    diff = mine - ref
    rel = diff / np.maximum(np.abs(ref), 1e-12)
    return {"abs": float(diff.max()), "rel": float(rel.max())}
