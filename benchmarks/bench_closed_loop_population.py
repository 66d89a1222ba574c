"""Benchmark: the closed loop on rooms the controller was not tuned on.

The experiment's recipe on rooms of the solver population (``models.room.population``, seed 0) in
the Basel climate: for each room and season its panels serve, the experiment's training season
is simulated (synthetic weather, seed 1), picnn-mpc and picnn-mass 20/180 are trained with
``train``'s defaults, and the hottest and the coldest five days of the Basel typical year are
backtested with perfect forecasts by the thermostats (``thermostat``, ``thermostat-fixed``), the
oracle, and the MPCs: ``picnn-mpc-m0`` (no planning margin), ``picnn-mpc``, ``picnn-mass`` (the
margin), ``-wd`` (and the comfort watchdog), ``-floor`` (and the safety floor with its memory
of the panels falling short, as the service runs) and ``-floor0`` (the floor without
that memory). Runs without ``-wd`` or ``-floor`` have that guard off, as in the paper.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_closed_loop_population.py \\
        [--rooms room01,room07,room13,room16,room19] [--workers 2] \\
        [--out out/closed_loop_population.json] [--work out/closed_loop_population]

Writes every run's violation, energy, solver fallbacks and solve p95, and the comparisons, as
JSON with a plot beside it; progress goes to stderr. ``--work`` keeps every room's data, models
and runs for the next run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from models.control.horizon import capacity_from_data
from models.icnn.dataset import load_base_grid
from models.room.population import draw_rooms
from models.timebase import format_utc
from service.backtest.catalogue import BASEL_FILE, ExperimentConfig
from service.backtest.experiment import find_periods

REPO = Path(__file__).resolve().parents[1]
WEATHER_DIR = REPO.parent / "shared" / "data" / "weather"
#: controller -> (networks, planning margin K or None for the default, comfort watchdog,
#: safety floor, offset correction or None for off, the floor's memory of a shortfall of the
#: panels, h, or None for the default)
CONTROLLERS: dict[str, tuple[str | None, float | None, bool, bool, str | None, float | None]] = {
    "thermostat": (None, None, False, False, None, None),
    "thermostat-fixed": (None, None, False, False, None, None),
    "oracle": ("mpc", None, False, False, None, None),  # the networks only set its horizon
    "picnn-mpc-m0": ("mpc", 0.0, False, False, None, None),
    "picnn-mpc": ("mpc", None, False, False, None, None),
    "picnn-mpc-wd": ("mpc", None, True, False, None, None),
    "picnn-mpc-floor0": ("mpc", None, True, True, None, 0.0),
    "picnn-mpc-floor": ("mpc", None, True, True, None, None),
    "picnn-mpc-oc": ("mpc", None, True, True, "constant", None),
    "picnn-mpc-oci": ("mpc", None, True, True, "integrating", None),
    "picnn-mass": ("mass", None, False, False, None, None),
    "picnn-mass-wd": ("mass", None, True, False, None, None),
    "picnn-mass-floor0": ("mass", None, True, True, None, 0.0),
    "picnn-mass-floor": ("mass", None, True, True, None, None),
    "picnn-mass-oc": ("mass", None, True, True, "constant", None),
    "picnn-mass-oci": ("mass", None, True, True, "integrating", None),
}
PERIOD_OF_SEASON = {"cooling": "basel-hot", "heating": "basel-cold"}


def say(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def cli(args: list[str], log: Path) -> None:
    """One ``icnn-mpc`` command, its output into ``log``; raises on a non-zero exit."""
    with log.open("w", encoding="utf-8") as handle:
        code = subprocess.call([sys.executable, "-m", "service.cli", *args], stdout=handle,
                               stderr=subprocess.STDOUT, cwd=REPO)
    if code != 0:
        raise RuntimeError(f"icnn-mpc {args[0]} failed ({code}); see {log}")


def run_season(room: str, params: dict[str, Any], season: str, start_s: int, days: int,
               work: Path, controllers: tuple[str, ...] = tuple(CONTROLLERS)) -> dict[str, Any]:
    """Data, networks and the five backtests of one room and season (reused when present)."""
    recipe = ExperimentConfig(out=work).training[season]
    folder = work / f"{room}-{season}"
    folder.mkdir(parents=True, exist_ok=True)
    room_file = folder / "room.json"
    room_file.write_text(json.dumps(params))
    data = folder / "data.csv"
    if not data.is_file():
        cli(["simulate-data", "--room", str(room_file), "--out", str(data), "--start",
             recipe.start, "--days", str(recipe.days), "--seed", str(recipe.seed), "--mode",
             season], folder / "simulate.log")
    for form in ("mpc", "mass"):
        for minutes in (20, 180):
            model = folder / f"{form}{minutes}.json"
            if not model.is_file():
                cli(["train", "--data", str(data), "--arch", "picnn", "--variant", form,
                     "--step-minutes", str(minutes), "--out", str(model)],
                    folder / f"train-{form}{minutes}.log")
    capacity = capacity_from_data(load_base_grid(data).grid.heat_energy_kwh, season)
    runs: dict[str, Any] = {}
    for name in controllers:
        variant, margin, watchdog, floor, offset, memory_h = CONTROLLERS[name]
        out = folder / name
        if not (out / "kpi.json").is_file():
            kind = name if name in ("thermostat", "thermostat-fixed", "oracle") else "mpc"
            args = ["backtest", "--controller", kind, "--room", str(room_file), "--weather",
                    str(WEATHER_DIR / BASEL_FILE), "--start", format_utc(start_s), "--days",
                    str(days), "--max-heat-kwh", f"{capacity:.6f}", "--out", str(out)]
            if variant is not None:
                args += ["--model", str(folder / f"{variant}20.json"),
                         "--model", str(folder / f"{variant}180.json")]
            if margin is not None:
                args += ["--planning-margin", str(margin)]
            if kind == "mpc" and not watchdog:
                args += ["--comfort-watchdog", "0"]
            if kind == "mpc":
                args += ["--safety-floor", "on" if floor else "off"]
            if offset is not None:
                args += ["--offset-correction", offset]
            if memory_h is not None:
                args += ["--shortfall-memory", str(memory_h)]
            cli(args, folder / f"backtest-{name}.log")
        kpi = json.loads((out / "kpi.json").read_text())
        runs[name] = {
            "violation_kh": kpi["comfort_violation_kh"],
            "max_violation_k": kpi["max_violation_k"],
            "energy_kwh": kpi["cooling_energy_kwh"] + kpi["heating_energy_kwh"],
            "solver_fallbacks": kpi.get("solver_fallbacks"),
            "solve_p95_ms": (kpi.get("solve_time_ms") or {}).get("p95"),
            "watchdog_cycles": (kpi.get("fallbacks") or {}).get("comfort_watchdog", 0),
            "floor_cycles": kpi.get("floor_cycles", 0),
            "cycles": kpi.get("cycles", 0),
        }
    say(f"{room} {season}: " + ", ".join(
        f"{n} {r['violation_kh']:.2f} K h / {r['energy_kwh']:.1f} kWh" for n, r in runs.items()))
    return {"room": room, "season": season, "period": PERIOD_OF_SEASON[season],
            "start": format_utc(start_s), "days": days, "max_heat_kwh": capacity, "runs": runs}


def compare(results: list[dict[str, Any]]) -> dict[str, Any]:
    """What the runs say: the margin's effect, comfort against the thermostat, energy."""
    def count(test: Any) -> str:
        try:
            hits = [f"{r['room']}-{r['season']}" for r in results if test(r["runs"])]
        except KeyError as missing:
            return f"not run ({missing})"
        return f"{len(hits)} of {len(results)}: {', '.join(hits)}"

    tol = 0.05  # K h: what counts as the same comfort
    return {
        "margin_improves_comfort": count(
            lambda r: r["picnn-mpc"]["violation_kh"] < r["picnn-mpc-m0"]["violation_kh"] - tol),
        "picnn_mpc_comfort_at_or_below_thermostat": count(
            lambda r: r["picnn-mpc"]["violation_kh"] <= r["thermostat"]["violation_kh"] + tol),
        "picnn_mass_comfort_at_or_below_thermostat": count(
            lambda r: r["picnn-mass"]["violation_kh"] <= r["thermostat"]["violation_kh"] + tol),
        # the experiment's target: energy within 15 % of the oracle's at comparable comfort
        # (at most 0.5 K h or 25 % more violation than the oracle's)
        "picnn_mpc_energy_within_15pct_of_oracle_at_comparable_comfort": count(
            lambda r: r["picnn-mpc"]["energy_kwh"] <= 1.15 * r["oracle"]["energy_kwh"] + 0.1
            and r["picnn-mpc"]["violation_kh"] <= r["oracle"]["violation_kh"]
            + max(0.5, 0.25 * r["oracle"]["violation_kh"])),
        # the watchdog: comfort at or below the thermostat's, and no change where it never trips
        "picnn_mpc_wd_comfort_at_or_below_thermostat": count(
            lambda r: r["picnn-mpc-wd"]["violation_kh"] <= r["thermostat"]["violation_kh"] + tol),
        "picnn_mass_wd_comfort_at_or_below_thermostat": count(
            lambda r: r["picnn-mass-wd"]["violation_kh"]
            <= r["thermostat"]["violation_kh"] + tol),
        # the safety floor: comfort at or below the thermostat's in every room-season
        "picnn_mpc_floor_comfort_at_or_below_thermostat": count(
            lambda r: r["picnn-mpc-floor"]["violation_kh"]
            <= r["thermostat"]["violation_kh"] + tol),
        "picnn_mass_floor_comfort_at_or_below_thermostat": count(
            lambda r: r["picnn-mass-floor"]["violation_kh"]
            <= r["thermostat"]["violation_kh"] + tol),
        "picnn_mpc_floor_energy_at_or_below_thermostat": count(
            lambda r: r["picnn-mpc-floor"]["energy_kwh"] <= r["thermostat"]["energy_kwh"]),
        "picnn_mpc_floor_energy_15pct_below_fixed_setpoint": count(
            lambda r: r["picnn-mpc-floor"]["energy_kwh"]
            <= 0.85 * r["thermostat-fixed"]["energy_kwh"]),
        # offset-free planning, on top of the floor and the watchdog (as the service would run it)
        **{f"{form.replace('-', '_')}_{oc}_comfort_at_or_below_thermostat": count(
            lambda r, n=f"{form}-{oc}": r[n]["violation_kh"]
            <= r["thermostat"]["violation_kh"] + tol)
           for form in ("picnn-mpc", "picnn-mass") for oc in ("oc", "oci")},
        **{f"{form.replace('-', '_')}_{oc}_comfort_better_than_floor_alone": count(
            lambda r, n=f"{form}-{oc}", f=f"{form}-floor": r[n]["violation_kh"]
            < r[f]["violation_kh"] - tol)
           for form in ("picnn-mpc", "picnn-mass") for oc in ("oc", "oci")},
        **{f"{form.replace('-', '_')}_{oc}_comfort_worse_than_floor_alone": count(
            lambda r, n=f"{form}-{oc}", f=f"{form}-floor": r[n]["violation_kh"]
            > r[f]["violation_kh"] + tol)
           for form in ("picnn-mpc", "picnn-mass") for oc in ("oc", "oci")},
        **{f"{form.replace('-', '_')}_{oc}_energy_within_5pct_of_oracle": count(
            lambda r, n=f"{form}-{oc}": r[n]["energy_kwh"] <= 1.05 * r["oracle"]["energy_kwh"])
           for form in ("picnn-mpc", "picnn-mass") for oc in ("oc", "oci", "floor")},
        "watchdog_changes_nothing_where_it_never_trips": count(
            lambda r: r["picnn-mpc-wd"]["watchdog_cycles"] == 0
            and r["picnn-mpc-wd"]["violation_kh"] == r["picnn-mpc"]["violation_kh"]),
        "solver_fallbacks": sum(int(run["solver_fallbacks"] or 0) for r in results
                                for run in r["runs"].values()),
    }


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4.5))
    names = [name for name in CONTROLLERS if name in results[0]["runs"]]
    width = 0.8 / len(names)
    for k, name in enumerate(names):
        ax.bar([i + k * width for i in range(len(results))],
               [max(r["runs"][name]["violation_kh"], 1e-3) for r in results], width, label=name)
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(results))],
                  [f"{r['room']}\n{r['season']}" for r in results])
    ax.set(yscale="log", ylabel="comfort violation, K h (5 days)",
           title="Closed loop on rooms the controller was not tuned on (Basel, perfect forecast)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rooms", default="room01,room07,room13,room16,room19",
                        help="room names of the population, or 'basel': all its Basel rooms")
    parser.add_argument("--population-seed", type=int, default=0,
                        help="the population's seed (0: the rooms the solver work used)")
    parser.add_argument("--days", type=int, default=5)
    parser.add_argument("--controllers", default=",".join(CONTROLLERS),
                        help="the controllers to run, comma-separated (default: all)")
    parser.add_argument("--workers", type=int, choices=(1, 2), default=2)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "closed_loop_population.json")
    parser.add_argument("--work", type=Path, default=REPO / "out" / "closed_loop_population")
    args = parser.parse_args()
    population = {room.name: room for room in draw_rooms(20, seed=args.population_seed)}
    wanted = [name.strip() for name in args.rooms.split(",") if name.strip()]
    if wanted == ["basel"]:
        wanted = [name for name, room in population.items() if room.climate == "basel"]
    unknown = [name for name in wanted if name not in population]
    if unknown:
        parser.error(f"unknown rooms {unknown}; the population has room00 to room19")
    not_basel = [name for name in wanted if population[name].climate != "basel"]
    if not_basel:
        parser.error(f"rooms {not_basel} are not in the Basel climate (both periods are Basel's)")
    controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    if not controllers or any(c not in CONTROLLERS for c in controllers):
        parser.error(f"--controllers: choose from {', '.join(CONTROLLERS)}")
    config = ExperimentConfig(out=args.work, weather_dir=WEATHER_DIR, days=args.days,
                              periods=("basel-hot", "basel-cold"))
    starts = {p.name: int(p.start_s) for p in find_periods(config)}
    jobs = []
    for name in wanted:
        room = population[name]
        seasons = ["cooling"] + (["heating"] if room.params.mode != "cooling" else [])
        for season in seasons:
            jobs.append((name, dataclasses.asdict(room.params), season,
                         starts[PERIOD_OF_SEASON[season]], args.days, args.work, controllers))
    say(f"{len(jobs)} room-seasons, {args.workers} at a time")
    with ThreadPoolExecutor(args.workers) as pool:
        results = list(pool.map(lambda job: run_season(*job), jobs))
    document = {"rooms": wanted, "population_seed": args.population_seed, "days": args.days,
                "results": results,
                "comparisons": compare(results)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=1) + "\n")
    plot(results, args.out.with_suffix(".png"))
    print(json.dumps(document["comparisons"], indent=1))
    say(f"wrote {args.out} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
