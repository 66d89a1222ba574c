"""The paper's experiment in one command: train, then backtest every controller on real weather.

Periods (``payerne-hot``, ``basel-hot``, ``basel-cold``: five whole UTC days each, picked by the
daily mean ambient temperature), scenarios (``perfect``, ``noisy``, ``events``), networks and
controllers are those of :mod:`service.backtest.catalogue`. A season's networks train on a
simulated season of the same room under the synthetic weather (:mod:`models.weather.synthetic`),
so the real weather stays out of sample; its panel capacity is
:func:`models.control.horizon.capacity_from_data` of that training table, the same for every
period and controller of the season. The events' seed is the first from ``--seed`` on whose draw
holds at least one event of each kind within the period.

Everything lands below DIR: ``models/<season>/`` (the training table and the artifacts, reused
while their recipe is unchanged), ``runs/<period>/<scenario>/<controller>/`` (each backtest's
output, reused while its spec and models are unchanged), ``<period>-<scenario>.png``,
``results.json`` and ``results.md``. The recipe and its reasons:
``docs/backtest-and-experiment.md``, "icnn-mpc experiment".
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, cast

import numpy as np

from models.errors import ConfigError
from models.room.disturbances import DisturbanceProcess, Disturbances
from models.timebase import format_utc, parse_utc
from models.weather.files import read_weather
from models.weather.series import WeatherSeries
from service.backtest.catalogue import (
    BASEL_FILE,
    MPC_CONTROLLERS,
    NETWORKS,
    PAYERNE_FILE,
    SCENARIOS,
    ExperimentConfig,
    Period,
    RunTask,
    TrainingRecipe,
    is_mpc,
    paper_events,
)

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# periods


def extreme_window(weather: WeatherSeries, days: int, *, hottest: bool, before_days: int = 0,
                   after_days: int = 0) -> tuple[int, float]:
    """(start, mean C) of the ``days`` whole UTC days with the highest (or lowest) mean ambient
    temperature, keeping ``before_days`` and ``after_days`` of the record around them."""
    first_day = -(-weather.start_s // 86400)
    last_day = weather.end_s // 86400  # exclusive
    per_day = 86400 // weather.step_s
    means = []
    for day in range(first_day, last_day):
        i = (day * 86400 - weather.start_s) // weather.step_s
        means.append(float(np.mean(weather.ambient_temperature_c[i : i + per_day])))
    candidates = range(before_days, len(means) - days - after_days + 1)
    if not candidates:
        raise ConfigError(f"experiment: the weather record of {len(means)} days is too short "
                          f"for {days} days with {before_days} + {after_days} days around them")
    window = [float(np.mean(means[s : s + days])) for s in candidates]
    best = int(np.argmax(window) if hottest else np.argmin(window))
    return (first_day + candidates[best]) * 86400, window[best]


def find_periods(config: ExperimentConfig) -> list[Period]:
    """The experiment's periods from the weather files (ConfigError when a file is missing)."""
    missing = [str(config.weather_dir / f) for f in (PAYERNE_FILE, BASEL_FILE)
               if not (config.weather_dir / f).is_file()]
    if missing:
        raise ConfigError(f"experiment: weather file(s) missing: {', '.join(missing)}; give "
                          f"--weather-dir DIR holding {PAYERNE_FILE} and {BASEL_FILE}")
    payerne = read_weather(config.weather_dir / PAYERNE_FILE)
    basel = read_weather(config.weather_dir / BASEL_FILE)
    warm = math.ceil(config.warmup_days)
    out = []
    for name, file, series, hottest, season in (
            ("payerne-hot", PAYERNE_FILE, payerne, True, "cooling"),
            ("basel-hot", BASEL_FILE, basel, True, "cooling"),
            ("basel-cold", BASEL_FILE, basel, False, "heating")):
        if name not in config.periods:
            continue
        # a record of one month must hold the warm-up and the last day's forecast; a typical
        # year repeats, but the window stays inside it all the same
        start, mean = extreme_window(series, config.days, hottest=hottest, before_days=warm,
                                     after_days=2)
        out.append(Period(name, file, start, config.days, season, mean))  # type: ignore[arg-type]
    return out


def event_seed(seed: int, days: int, rates: Disturbances, tries: int = 1000) -> int:
    """The first seed from ``seed`` whose events hold a blinds opening and a lost connection in
    ``days`` days (the draws start at the period's first minute, whatever its date)."""
    for candidate in range(seed, seed + tries):
        process = DisturbanceProcess(rates, candidate)
        blinds = lost = False
        for minute in range(days * 1440):
            t = 60 * minute
            blinds |= process.blinds_open(t)
            lost |= process.connection_lost(t)
        if blinds and lost:
            return candidate
    raise ConfigError(f"experiment: no seed in {seed}..{seed + tries - 1} draws both events")


# --------------------------------------------------------------------------------------------
# training


def _log_summary(log_path: Path, title: str, summary: dict[str, Any]) -> None:
    """Append one step's summary (JSON) under its title to the season's training log."""
    with log_path.open("a", encoding="utf-8") as handle:
        handle.write(f"# {title}\n{json.dumps(summary, indent=1)}\n\n")


def networks_for(controllers: Sequence[str]) -> list[str]:
    """The networks (names of :data:`NETWORKS`) the controllers need, in catalogue order."""
    need = {n for c in controllers if c in MPC_CONTROLLERS for n in MPC_CONTROLLERS[c].networks}
    return [n for n in NETWORKS if n in need]


def train_season(recipe: TrainingRecipe, root: Path, say: Callable[[str], None],
                 networks: Sequence[str] = tuple(NETWORKS)) -> tuple[dict[str, Path], float]:
    """The season's networks (name -> artifact) and the panel capacity from its training table.

    The table and every network are reused from ``root`` when the recipe is unchanged; networks
    missing there are trained (and a changed recipe trains all of them again).
    """
    from models.control.horizon import capacity_from_data
    from models.icnn.dataset import load_base_grid
    from models.icnn.forms import FitSettings, form_name
    from models.room.simdata import SimulationConfig
    from service.cli import CommandError
    from service.cli.simulate_data import write_simulated_data
    from service.cli.train import train_artifact

    unknown = sorted(set(networks) - set(NETWORKS))
    if unknown:
        raise ConfigError(f"experiment: unknown networks {unknown}")
    folder = root / recipe.season
    folder.mkdir(parents=True, exist_ok=True)
    manifest = folder / "recipe.json"
    data = folder / "data.csv"
    paths = {name: folder / f"{name}.json" for name in networks}
    done = (manifest.is_file() and json.loads(manifest.read_text()).get("key") == recipe.key()
            and data.is_file())
    log_path = folder / "training.log"
    if not done:
        manifest.unlink(missing_ok=True)
        for stale in folder.glob("*.json"):
            stale.unlink()
        say(f"training the {recipe.season} networks: simulating {recipe.days} days from "
            f"{recipe.start} (synthetic weather, seed {recipe.seed})")
        simulation = SimulationConfig(start_s=parse_utc(recipe.start), days=float(recipe.days),
                                      seed=recipe.seed, mode=recipe.season)
        simulated = write_simulated_data(data, simulation)
        _log_summary(log_path, f"simulate-data {recipe.season}: {recipe.days} days from "
                     f"{recipe.start}, seed {recipe.seed}", simulated)
        manifest.write_text(json.dumps({"key": recipe.key(), **asdict(recipe)}, indent=1))
    for name, path in paths.items():
        if path.is_file():
            continue
        arch, variant, minutes = NETWORKS[name]
        started = time.perf_counter()
        settings = FitSettings(epochs=None if arch == "armax" else recipe.epochs)
        part = Path(str(path) + ".part")
        try:
            summary = train_artifact(data, part, form_name(arch, variant), minutes, settings)
        except CommandError as exc:
            raise ConfigError(f"experiment: training {name} for {recipe.season} failed: "
                              f"{exc}") from exc
        _log_summary(log_path, f"train {name} ({recipe.season})", summary)
        part.replace(path)  # a run cut short leaves no half-trained file
        say(f"trained {name} for {recipe.season} in {time.perf_counter() - started:.0f} s")
    grid = load_base_grid(data).grid
    capacity = capacity_from_data(grid.heat_energy_kwh, recipe.season)
    return paths, capacity


# --------------------------------------------------------------------------------------------
# runs


def run_task(task: RunTask) -> dict[str, Any]:
    """One backtest of the experiment (in a worker process); returns its kpi document."""
    from models.room.plant import RoomParameters
    from service.backtest.figures import plot_run
    from service.backtest.kpi import write_outputs
    from service.backtest.loop import BacktestSpec, ControllerKind, ForecastKind, run_backtest
    from service.config import RoomSettings
    from service.runtime import load_room_model
    from service.simroom.device import WeatherSource

    out = Path(task.out)
    key = task.key()
    kpi_path = out / "kpi.json"
    if kpi_path.is_file():
        cached: dict[str, Any] = json.loads(kpi_path.read_text())
        if cached.get("experiment_key") == key:
            cached["cached"] = True
            return cached
    forecast, events = SCENARIOS[task.scenario]
    room = RoomSettings(name="room", models=[Path(p) for p in task.models],
                        max_heat_kwh=task.max_heat_kwh, steps=task.steps, solver=task.solver,
                        planning_margin_k=task.planning_margin_k,
                        comfort_watchdog_kh=task.comfort_watchdog_kh,
                        safety_floor=task.safety_floor)
    model = load_room_model(room) if task.models else None
    kind = cast(ControllerKind, "mpc" if is_mpc(task.controller) else
                task.controller.split("-")[0])
    spec = BacktestSpec(kind, task.start_s, float(task.days), room, RoomParameters(),
                        cast(ForecastKind, forecast), events, task.seed, task.warmup_days,
                        event_rates=replace(paper_events(), blinds_per_day=task.event_rates[0],
                                            connection_loss_per_day=task.event_rates[1]),
                        oracle_pwm_period_s=1200 if task.controller == "oracle-1200s" else 60)
    result = run_backtest(spec, WeatherSource(task.weather_path, task.seed), model)
    kpi = write_outputs(result, out, {"experiment_key": key, "period": task.period,
                                      "scenario": task.scenario, "controller": task.controller,
                                      "weather": task.weather_path})
    plot_run(result, kpi, out / "run.png", task.controller)
    return kpi


def tasks_for(config: ExperimentConfig, periods: Sequence[Period],
              models: dict[str, dict[str, Path]],
              capacity: dict[str, float]) -> list[RunTask]:
    tasks = []
    seeds = {name: event_seed(config.seed, config.days, paper_events()) if events
             else config.seed for name, (_, events) in SCENARIOS.items()}
    for period in periods:
        for scenario in config.scenarios:
            for controller in config.controllers:
                mpc = MPC_CONTROLLERS.get(controller)
                paths = () if mpc is None else tuple(str(models[period.season][n])
                                                     for n in mpc.networks)
                tasks.append(RunTask(
                    period.name, scenario, controller,
                    str(config.weather_dir / period.weather_file), period.start_s, period.days,
                    paths, capacity[period.season], seeds[scenario], config.warmup_days,
                    str(config.out / "runs" / period.name / scenario / controller),
                    steps=None if mpc is None else mpc.steps, solver=config.solver,
                    planning_margin_k=config.planning_margin_k))
    return tasks


def run_experiment(config: ExperimentConfig,
                   say: Callable[[str], None] = lambda s: print(s, file=sys.stderr,
                                                                flush=True)) -> dict[str, Any]:
    """Everything of the module docstring; returns the results document."""
    from service.backtest.report import comparison_figures, results_document, write_results

    started = time.perf_counter()
    periods = find_periods(config)
    for p in periods:
        say(f"period {p.name}: {format_utc(p.start_s)} + {p.days} days ({p.season}, mean "
            f"ambient {p.mean_ambient_c:.1f} C, {p.weather_file})")
    seasons = sorted({p.season for p in periods})
    models: dict[str, dict[str, Path]] = {}
    capacity: dict[str, float] = {}
    for season in seasons:
        models[season], capacity[season] = train_season(config.training[season],
                                                        config.out / "models", say,
                                                        networks_for(config.controllers))
        say(f"{season}: panel capacity from the training data {capacity[season]:.4f} kWh per "
            "20 minutes")
    tasks = tasks_for(config, periods, models, capacity)
    say(f"{len(tasks)} backtests with {config.workers} worker(s)")
    kpis: list[dict[str, Any]] = []
    if config.workers == 1:
        for i, task in enumerate(tasks, 1):
            kpis.append(_announce(run_task(task), task, i, len(tasks), say))
    else:
        with ProcessPoolExecutor(config.workers, mp_context=get_context("spawn")) as pool:
            for i, (task, kpi) in enumerate(zip(tasks, pool.map(run_task, tasks),
                                                strict=True), 1):
                kpis.append(_announce(kpi, task, i, len(tasks), say))
    document = results_document(config, periods, capacity, tasks, kpis,
                                time.perf_counter() - started)
    write_results(document, config.out)
    comparison_figures(config, periods, tasks)
    say(f"wrote {config.out / 'results.json'} and {config.out / 'results.md'}")
    return document


def _announce(kpi: dict[str, Any], task: RunTask, i: int, n: int,
              say: Callable[[str], None]) -> dict[str, Any]:
    solve = kpi["solve_time_ms"]
    say(f"[{i}/{n}] {task.period} {task.scenario} {task.controller}: "
        f"violation {kpi['comfort_violation_kh']:.2f} Kh, cooling "
        f"{kpi['cooling_energy_kwh']:.2f} kWh, heating {kpi['heating_energy_kwh']:.2f} kWh, "
        f"fallback {kpi['fallback_fraction']}, solve p95 {solve['p95']} ms"
        + (" (cached)" if kpi.get("cached") else f" ({kpi['wall_s']:.0f} s)"))
    return kpi
