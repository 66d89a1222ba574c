"""Benchmark of the MPC solvers on the same problems: speed, optimality gap, constraint violation.

Problems come from windows of measured (or simulated) data on the base grid, with the horizon's
measured weather as a perfect forecast and the paper's comfort band. States are taken from the
mode's season (cooling only where the panels delivered no heating in the preceding day, and vice
versa); half are drawn among states where the room, left alone, would leave the band, half
uniformly. Every solver sees every case, in turns within a case; each time includes building the
problem.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.control.comfort import ComfortBand
from models.control.mpc import MPCProblem, MPCSettings, MPCSolution
from models.control.solvers import EXACT_SOLVERS, SOLVERS, solve
from models.icnn.features import BaseGrid
from models.icnn.rollout import Horizon, RolloutWindow, valid_starts

#: Costs below this are treated as this in relative gaps (a plan of no heat costs exactly 0).
COST_FLOOR = 1e-6


@dataclass(frozen=True)
class BenchCase:
    """One benchmark state: where it starts and whether the band binds without heat."""

    start_index: int
    binding: bool


def select_cases(
    grid: BaseGrid,
    horizon: Horizon,
    comfort: ComfortBand,
    settings: MPCSettings,
    cases: int,
    seed: int,
) -> list[BenchCase]:
    """``cases`` start indices: half where no heat leaves the band, the rest uniformly."""
    rng = np.random.default_rng(seed)
    starts = valid_starts(grid, horizon)
    starts = starts[_in_season(grid, starts, settings)]
    if starts.size == 0:
        raise ValueError(
            f"no start index has the history and horizon the solvers need in {settings.mode} season"
        )
    pool = [int(j) for j in rng.permutation(starts)[: max(10 * cases, 500)]]
    binds = {j: _binds(grid, horizon, comfort, settings, j) for j in pool}
    chosen = [j for j in pool if binds[j]][: cases // 2]
    taken = set(chosen)
    chosen += [j for j in pool if j not in taken][: cases - len(chosen)]
    return [BenchCase(j, binds[j]) for j in chosen]


def _in_season(
    grid: BaseGrid, starts: NDArray[np.int64], settings: MPCSettings
) -> NDArray[np.bool_]:
    """True where the preceding day's measured heat has the sign of the mode (or is zero)."""
    day = 72  # base periods in 24 h
    heat = np.nan_to_num(grid.heat_energy_kwh)
    begin = np.maximum(starts - day, 0)
    positive = np.concatenate([[0.0], np.cumsum(np.maximum(heat, 0.0))])
    negative = np.concatenate([[0.0], np.cumsum(np.minimum(heat, 0.0))])
    in_season: NDArray[np.bool_] = (
        (positive[starts] - positive[begin]) <= 0.0
        if settings.mode == "cooling"
        else (negative[starts] - negative[begin]) >= 0.0
    )
    return in_season


def _problem(
    grid: BaseGrid, horizon: Horizon, comfort: ComfortBand, settings: MPCSettings, start: int
) -> MPCProblem:
    window = RolloutWindow.from_grid(grid, horizon, np.array([start]))
    return MPCProblem.build(horizon, window, comfort, settings)


def _binds(
    grid: BaseGrid, horizon: Horizon, comfort: ComfortBand, settings: MPCSettings, start: int
) -> bool:
    problem = _problem(grid, horizon, comfort, settings, start)
    return bool(np.any(problem.minimal_slack(problem.rollout(np.zeros(horizon.n_steps))) > 0))


@dataclass(frozen=True)
class CaseResult:
    solver: str
    time_s: float
    solution: MPCSolution
    violation_k: float
    case_type: str


def run_cases(
    grid: BaseGrid,
    horizon: Horizon,
    comfort: ComfortBand,
    settings: MPCSettings,
    cases: Sequence[BenchCase],
    solvers: Sequence[str],
    progress: Callable[[int, int], None] | None = None,
) -> list[list[CaseResult]]:
    """For every case, every solver's result; times include building the problem."""
    unknown = [s for s in solvers if s not in SOLVERS]
    if unknown:
        raise ValueError(f"unknown solver(s) {unknown}; known: {sorted(SOLVERS)}")
    results: list[list[CaseResult]] = []
    for i, case in enumerate(cases):
        row = []
        for name in solvers:
            begin = time.perf_counter()
            problem = _problem(grid, horizon, comfort, settings, case.start_index)
            sol = solve(problem, name)
            elapsed = time.perf_counter() - begin
            kind = case_type(problem, sol)
            row.append(CaseResult(name, elapsed, sol, sol.band_violation_k(problem), kind))
        results.append(row)
        if progress is not None:
            progress(i + 1, len(cases))
    return results


def summarise(
    cases: Sequence[BenchCase], results: Sequence[Sequence[CaseResult]], baseline: str = "cobyla"
) -> dict[str, object]:
    """The ``bench.json`` document of ``icnn-mpc bench-solver`` (README.md, Usage), with every
    case recorded.

    Gaps are measured against the best plan any solver found for the case (``J_best``) and
    against the baseline: relative ``(J - J_ref) / max(|J_ref|, COST_FLOOR)`` and absolute
    ``J - J_ref``. A gap is ``null`` where a solver returned no plan for some case (its count
    is ``no_plan``): JSON has no infinity.
    """
    solvers = [r.solver for r in results[0]]
    costs = np.array([[r.solution.cost for r in row] for row in results])  # (cases, solvers)
    # each case's type as the first exact solver saw it, so that every solver is split alike
    reference = next((j for j, name in enumerate(solvers) if name in EXACT_SOLVERS), None)
    types = [row[reference].case_type if reference is not None else "other" for row in results]
    finite = np.where(np.isfinite(costs), costs, np.inf)
    best = finite.min(axis=1)
    out: dict[str, dict[str, object]] = {}
    medians: dict[str, float] = {}
    for j, name in enumerate(solvers):
        times = np.array([row[j].time_s for row in results]) * 1e3
        violations = np.array([row[j].violation_k for row in results])
        statuses: dict[str, int] = {}
        for row in results:
            key = str(row[j].solution.status)
            statuses[key] = statuses.get(key, 0) + 1
        medians[name] = float(np.median(times))
        out[name] = {
            "median_ms": medians[name],
            "p95_ms": float(np.percentile(times, 95)),
            "max_ms": float(times.max()),
            "max_objective_gap_rel": _max_or_none(_relative(finite[:, j], best)),
            "max_objective_gap_abs": _max_or_none(_absolute(finite[:, j], best)),
            "max_violation_k": float(np.nanmax(violations))
            if np.any(np.isfinite(violations))
            else None,
            "statuses": statuses,
            "no_plan": int(np.sum(~np.isfinite(costs[:, j]))),
            "by_case_type": _times_by_type(times, types),
        }
        if name != baseline and baseline in solvers:
            k = solvers.index(baseline)
            out[name]["max_gap_vs_cobyla_rel"] = _max_or_none(_relative(finite[:, j], finite[:, k]))
            out[name]["max_gap_vs_cobyla_abs"] = _max_or_none(_absolute(finite[:, j], finite[:, k]))
    for name in solvers:
        if baseline in medians:
            out[name]["speedup_vs_cobyla"] = medians[baseline] / medians[name]
    per_case = [
        {
            "start_index": case.start_index,
            "binding": case.binding,
            "case_type": kind,
            "best_cost": _finite_or_none(float(b)),
            "solvers": {r.solver: case_record(r, float(b)) for r in row},
        }
        for case, row, b, kind in zip(cases, results, best, types, strict=True)
    ]
    return {
        "cases": len(cases),
        "binding_cases": int(sum(c.binding for c in cases)),
        "cost_floor": COST_FLOOR,
        "solvers": out,
        "per_case": per_case,
    }


def case_record(result: CaseResult, best_cost: float) -> dict[str, object]:
    """One solver's answer on one case, as recorded in ``bench.json``."""
    sol = result.solution
    record: dict[str, object] = {
        "cost": _finite_or_none(sol.cost),
        "status": str(sol.status),
        "message": sol.message,
        "time_ms": result.time_s * 1e3,
        "violation_k": _finite_or_none(result.violation_k),
        "gap_abs": _finite_or_none(sol.cost - best_cost),
        "gap_rel": _finite_or_none(
            float(_relative(np.array([sol.cost]), np.array([best_cost]))[0])
        ),
        "u_kwh": [float(v) for v in sol.u_kwh],
    }
    cert = sol.certificate
    if cert is not None:
        record["certificate"] = {
            "method": cert.method,
            "lower_bound": _finite_or_none(cert.lower_bound),
            "gap": _finite_or_none(cert.gap),
            "nodes": cert.nodes,
        }
    return record


#: A lower comfort bound counts as active within this of the predicted temperature, K.
ACTIVE_BOUND_K = 1e-6


def case_type(problem: MPCProblem, solution: MPCSolution) -> str:
    """What kind of problem ``solution`` answered, by its certificate and its plan.

    "trivial": no heat, proven without a QP; "lower bound": the lower comfort bound is active at
    the plan (or held it up: the solver needed its branch and bound); "upper only": the rest,
    settled by the epigraph QP of the whole box; "other": no certificate (COBYLA alone).
    """
    cert = solution.certificate
    if cert is None:
        return "other"
    if cert.nodes == 0:
        return "trivial"
    lower_active = problem.settings.enforce_lower_bound and bool(
        np.any(solution.room_temperature_c <= problem.lower_c + ACTIVE_BOUND_K)
    )
    return "lower bound" if lower_active or cert.nodes > 1 else "upper only"


def _times_by_type(times_ms: NDArray[np.float64], types: Sequence[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for kind in sorted(set(types)):
        t = times_ms[np.array([k == kind for k in types])]
        out[kind] = {
            "cases": int(t.size),
            "median_ms": float(np.median(t)),
            "p95_ms": float(np.percentile(t, 95)),
            "max_ms": float(t.max()),
        }
    return out


def _max_or_none(values: NDArray[np.float64]) -> float | None:
    return _finite_or_none(float(np.max(values)))


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _absolute(cost: NDArray[np.float64], reference: NDArray[np.float64]) -> NDArray[np.float64]:
    """cost - reference; inf where a solver gave no plan."""
    with np.errstate(invalid="ignore"):
        diff: NDArray[np.float64] = np.where(np.isinf(cost), np.inf, cost - reference)
    return diff


def _relative(cost: NDArray[np.float64], reference: NDArray[np.float64]) -> NDArray[np.float64]:
    """(cost - reference) / max(|reference|, COST_FLOOR); inf where a solver gave no plan, NaN
    where no solver did (inf / inf: the gap is undefined and reported as null)."""
    with np.errstate(invalid="ignore"):
        gap: NDArray[np.float64] = _absolute(cost, reference) / np.maximum(np.abs(reference),
                                                                           COST_FLOOR)
    return gap


def times_ms(results: Sequence[Sequence[CaseResult]]) -> dict[str, NDArray[np.float64]]:
    """Solve times per solver in milliseconds, for plots."""
    return {
        r.solver: np.array([row[j].time_s for row in results]) * 1e3
        for j, r in enumerate(results[0])
    }
