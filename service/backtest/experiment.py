"""The paper's experiment in one command: train, then backtest every controller on real weather.

Periods (five days each, whole UTC days, chosen by the daily mean ambient temperature):

- ``payerne-hot``: the hottest five days of the Payerne June 2016 record (measured, 1 minute),
  with the warm-up before them and a day of forecast after them inside the record;
- ``basel-hot``: the hottest five days of the Basel typical year;
- ``basel-cold``: the coldest five days of the Basel typical year, in heating mode.

Scenarios: ``perfect`` (the true weather as forecast), ``noisy`` (the forecast error of
:data:`service.backtest.loop.NOISY_FORECAST`) and ``events`` (perfect forecast, with blinds opened
by wind, lost actuator connection, sensor noise and dropouts; the same events for every
controller). Event rates are those the paper's first experiment met in its five days
(:data:`PAPER_EVENTS`: blinds opened once, the actuators lost three times), and the seed of the
events is the first from ``--seed`` on whose draw holds at least one of each within the period,
so that every kind of event is in the test (the draw does not depend on the controller).

Controllers: PICNN-MPC and FICNN-MPC ("mpc" networks of 20 and 180 minutes, the paper's horizon),
the thermostat (the controller without a model, which is ``serve``'s fallback), the oracle, and
the oracle with the MPC's pulse-width period of 1200 s ("oracle-1200s"; the oracle's own is one
minute, see :mod:`service.backtest.loop`). Beside the paper's, MPCs on a horizon of one model
(:data:`MPC_CONTROLLERS`): the stable "mass" form and the linear baseline ``armax``, 20-minute
models alone over 21 steps (7 h, "picnn-mass-7h", "armax-7h") or 72 steps (24 h, "-24h"), and
the "mass" form on the paper's two-model horizon ("picnn-mass-paper"), which tells the effect of
the form from that of the horizon. The oracle keeps the paper's horizon in every comparison.

Training data. The networks of a season are trained on a simulated season of the same room under
the built-in synthetic weather (:mod:`models.weather.synthetic`, Swiss plateau), May to September
in cooling, November to March in heating, so that the real weather files stay out of sample.
The panel capacity of the MPC and the oracle (``max_heat_kwh``) is the rule of
:func:`models.control.horizon.capacity_from_data` applied to that season's training table, the
same for every period and controller of the season.

Everything lands below DIR: ``models/<season>/`` (the training table and the artifacts, reused
when their recipe is unchanged), ``runs/<period>/<scenario>/<controller>/`` (each backtest's
kpi.json, tables and run.png, reused when their spec and models are unchanged),
``<period>-<scenario>.png`` (one figure per period and scenario), ``results.json`` and
``results.md``.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np

from models.control.comfort import DEFAULT_PLANNING_MARGIN_K
from models.control.solvers import DEFAULT_SOLVER, SOLVERS
from models.control.watchdog import DEFAULT_BUDGET_KH
from models.errors import ConfigError
from models.room.disturbances import DisturbanceProcess, Disturbances
from models.timebase import format_utc
from models.weather.files import read_weather
from models.weather.series import WeatherSeries

log = logging.getLogger(__name__)

PAYERNE_FILE = "payerne_bsrn_2016-06_1min.csv"
BASEL_FILE = "basel_typical_year_1h.csv"
#: the repository's default: the shared weather folder beside the checkout
DEFAULT_WEATHER_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "weather"
SCENARIOS: dict[str, tuple[str, bool]] = {  # name -> (forecast, events)
    "perfect": ("perfect", False),
    "noisy": ("noisy", False),
    "events": ("perfect", True),
}
#: the networks a season may train: name -> (arch, variant, sampling minutes); the file is
#: ``models/<season>/<name>.json``. The leak forms train on K-step rollouts (``train``'s default
#: for them: 6 steps at 20 minutes, 2 at 180), the paper's forms on one step.
NETWORKS: dict[str, tuple[str, str, int]] = {
    **{f"{arch}-mpc-{m}": (arch, "mpc", m) for arch in ("picnn", "ficnn") for m in (20, 180)},
    "picnn-mass-20": ("picnn", "mass", 20),
    "picnn-mass-180": ("picnn", "mass", 180),
    "armax-20": ("armax", "physics", 20),
}


@dataclass(frozen=True)
class MPCController:
    """An MPC of the experiment: its networks (names of :data:`NETWORKS`) and its horizon
    (``RoomSettings.steps``; None: the paper's 3 x 20 min + 2 x 180 min)."""

    networks: tuple[str, ...]
    steps: str | None = None


#: the one-model horizons: 21 x 20 min (7 h, the paper's length) and 72 x 20 min (24 h)
ONE_MODEL_7H = "20:21"
ONE_MODEL_24H = "20:72"
MPC_CONTROLLERS: dict[str, MPCController] = {
    "picnn-mpc": MPCController(("picnn-mpc-20", "picnn-mpc-180")),
    "ficnn-mpc": MPCController(("ficnn-mpc-20", "ficnn-mpc-180")),
    "picnn-mass-paper": MPCController(("picnn-mass-20", "picnn-mass-180")),
    "picnn-mass-7h": MPCController(("picnn-mass-20",), ONE_MODEL_7H),
    "armax-7h": MPCController(("armax-20",), ONE_MODEL_7H),
    "picnn-mass-24h": MPCController(("picnn-mass-20",), ONE_MODEL_24H),
    "armax-24h": MPCController(("armax-20",), ONE_MODEL_24H),
}
#: "oracle-1200s" is the oracle with the MPC's pulse-width period (1200 s instead of 60 s): the
#: share of a gap in comfort that comes from the coarser modulation, not from the model
CONTROLLERS = (*MPC_CONTROLLERS, "thermostat", "oracle", "oracle-1200s")
#: what a run without ``--controller`` backtests: all but the 24-hour horizons (72 decisions per
#: cycle; name them to run them)
DEFAULT_CONTROLLERS = tuple(c for c in CONTROLLERS if not c.endswith("-24h"))
#: the rates of the events scenario: per day, what the paper's first experiment met in five
PAPER_BLINDS_PER_DAY = 0.2
PAPER_CONNECTION_LOSS_PER_DAY = 0.6
Season = Literal["cooling", "heating"]


@dataclass(frozen=True)
class Period:
    name: str
    weather_file: str
    start_s: int
    days: int
    season: Season
    mean_ambient_c: float

    def describe(self) -> dict[str, Any]:
        return {"weather": self.weather_file, "start": format_utc(self.start_s),
                "end": format_utc(self.start_s + 86400 * self.days), "days": self.days,
                "season": self.season, "mean_ambient_c": round(self.mean_ambient_c, 2)}


@dataclass(frozen=True)
class TrainingRecipe:
    """How a season's networks are trained (the cache key of ``models/<season>/``)."""

    season: Season
    start: str
    days: int
    seed: int = 1
    epochs: int | None = None  # None: the paper's Table 1

    def key(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ExperimentConfig:
    out: Path
    weather_dir: Path = DEFAULT_WEATHER_DIR
    days: int = 5
    seed: int = 0
    workers: int = 1
    warmup_days: float = 2.0
    scenarios: tuple[str, ...] = tuple(SCENARIOS)
    periods: tuple[str, ...] = ("payerne-hot", "basel-hot", "basel-cold")
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    solver: str = DEFAULT_SOLVER
    #: how far inside the band the MPCs plan, K (the oracle plans on the band itself)
    planning_margin_k: float = DEFAULT_PLANNING_MARGIN_K
    training: dict[str, TrainingRecipe] = field(default_factory=lambda: {
        "cooling": TrainingRecipe("cooling", "2021-05-01", 153),
        "heating": TrainingRecipe("heating", "2020-11-01", 151),
    })

    def __post_init__(self) -> None:
        if not 1 <= self.workers <= 2:
            raise ConfigError(f"experiment: workers must be 1 or 2 (a shared machine), got "
                              f"{self.workers}")
        unknown = sorted(set(self.scenarios) - set(SCENARIOS))
        if unknown:
            raise ConfigError(f"experiment: unknown scenarios {unknown}; choose from "
                              f"{list(SCENARIOS)}")
        unknown = sorted(set(self.controllers) - set(CONTROLLERS))
        if unknown:
            raise ConfigError(f"experiment: unknown controllers {unknown}; choose from "
                              f"{list(CONTROLLERS)}")
        unknown = sorted(set(self.periods) - {"payerne-hot", "basel-hot", "basel-cold"})
        if unknown:
            raise ConfigError(f"experiment: unknown periods {unknown}")
        if self.solver not in SOLVERS:
            raise ConfigError(f"experiment: unknown solver {self.solver!r}; choose from "
                              f"{sorted(SOLVERS)}")
        if not 0.0 <= self.planning_margin_k <= 2.0:
            raise ConfigError(f"experiment: planning margin must be in 0..2 K, got "
                              f"{self.planning_margin_k}")
        if not 1 <= self.days <= 20:
            raise ConfigError(f"experiment: days must be in 1..20, got {self.days}")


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


def paper_events() -> Disturbances:
    from service.backtest.loop import EVENTS

    return replace(EVENTS, blinds_per_day=PAPER_BLINDS_PER_DAY,
                   connection_loss_per_day=PAPER_CONNECTION_LOSS_PER_DAY)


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


def _quiet_main(argv: list[str], log_path: Path) -> None:
    """Run an ``icnn-mpc`` sub-command with its stdout (a JSON summary) into ``log_path``."""
    from service.cli import main

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        status = main(argv)
    with log_path.open("a", encoding="utf-8") as handle:
        handle.write(f"$ icnn-mpc {' '.join(argv)}\n{buffer.getvalue()}\n")
    if status != 0:
        raise ConfigError(f"experiment: icnn-mpc {argv[0]} failed (status {status}); see "
                          f"{log_path}")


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
        _quiet_main(["simulate-data", "--out", str(data), "--start", recipe.start, "--days",
                     str(recipe.days), "--seed", str(recipe.seed), "--mode", recipe.season],
                    log_path)
        manifest.write_text(json.dumps({"key": recipe.key(), **asdict(recipe)}, indent=1))
    for name, path in paths.items():
        if path.is_file():
            continue
        arch, variant, minutes = NETWORKS[name]
        started = time.perf_counter()
        argv = ["train", "--data", str(data), "--arch", arch, "--variant", variant,
                "--step-minutes", str(minutes), "--out", str(path) + ".part"]
        if recipe.epochs is not None and arch != "armax":
            argv += ["--epochs", str(recipe.epochs)]
        _quiet_main(argv, log_path)
        Path(str(path) + ".part").replace(path)  # a run cut short leaves no half-trained file
        say(f"trained {name} for {recipe.season} in {time.perf_counter() - started:.0f} s")
    grid = load_base_grid(data).grid
    capacity = capacity_from_data(grid.heat_energy_kwh, recipe.season)
    return paths, capacity


# --------------------------------------------------------------------------------------------
# runs


@dataclass(frozen=True)
class RunTask:
    period: str
    scenario: str
    controller: str
    weather_path: str
    start_s: int
    days: int
    models: tuple[str, ...]
    max_heat_kwh: float
    seed: int
    warmup_days: float
    out: str
    event_rates: tuple[float, float] = (PAPER_BLINDS_PER_DAY, PAPER_CONNECTION_LOSS_PER_DAY)
    steps: str | None = None  # the MPC's horizon (RoomSettings.steps); None: the paper's
    solver: str = DEFAULT_SOLVER
    planning_margin_k: float = DEFAULT_PLANNING_MARGIN_K
    #: the service's comfort watchdog, as deployed (in the key: a changed default runs again)
    comfort_watchdog_kh: float = DEFAULT_BUDGET_KH

    def key(self) -> str:
        digest = hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode())
        for path in self.models:
            digest.update(Path(path).read_bytes())
        return digest.hexdigest()[:16]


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
                        comfort_watchdog_kh=task.comfort_watchdog_kh)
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


def is_mpc(controller: str) -> bool:
    """Whether the experiment's controller of that name is a learned MPC."""
    return controller in MPC_CONTROLLERS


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
