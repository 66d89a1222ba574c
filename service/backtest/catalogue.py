"""The experiment's catalogue: its weather files, periods, scenarios, networks and controllers,
and the records of a run (:class:`Period`, :class:`TrainingRecipe`, :class:`ExperimentConfig`,
:class:`RunTask`).

:mod:`service.backtest.experiment` runs what is named here and :mod:`service.backtest.report`
compares it; this module imports neither. ``docs/backtest-and-experiment.md`` describes the
scenarios, controllers and event rates.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from models.control.comfort import DEFAULT_PLANNING_MARGIN_K
from models.control.solvers import DEFAULT_SOLVER, SOLVERS
from models.control.watchdog import DEFAULT_BUDGET_KH
from models.errors import ConfigError
from models.room.disturbances import Disturbances
from models.timebase import format_utc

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
#: the experiment's periods (the module docstring of :mod:`service.backtest.experiment`)
PERIODS = ("payerne-hot", "basel-hot", "basel-cold")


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
    periods: tuple[str, ...] = PERIODS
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
        unknown = sorted(set(self.periods) - set(PERIODS))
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
    #: the service's safety floor, as deployed (in the key too)
    safety_floor: bool = True

    def key(self) -> str:
        digest = hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode())
        for path in self.models:
            digest.update(Path(path).read_bytes())
        return digest.hexdigest()[:16]


def paper_events() -> Disturbances:
    from service.backtest.loop import EVENTS

    return replace(EVENTS, blinds_per_day=PAPER_BLINDS_PER_DAY,
                   connection_loss_per_day=PAPER_CONNECTION_LOSS_PER_DAY)


def is_mpc(controller: str) -> bool:
    """Whether the experiment's controller of that name is a learned MPC."""
    return controller in MPC_CONTROLLERS
