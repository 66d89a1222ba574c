"""``icnn-mpc experiment``: the paper's experiment in one command.

Trains the networks it needs on simulated seasons (cached in DIR), backtests every controller of
:mod:`service.backtest.catalogue` on five-day periods of real weather under each scenario, and
writes the comparison (DIR/results.json, DIR/results.md) and one figure per period and
scenario (:mod:`service.backtest.experiment`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    from models.control.comfort import DEFAULT_PLANNING_MARGIN_K
    from models.control.solvers import DEFAULT_SOLVER, SOLVERS
    from service.backtest.catalogue import (
        CONTROLLERS,
        DEFAULT_CONTROLLERS,
        DEFAULT_WEATHER_DIR,
        PERIODS,
        SCENARIOS,
    )

    parser = subparsers.add_parser(
        "experiment",
        help="the paper's experiment: train, backtest every controller, compare",
        description=(
            "Train PICNN and FICNN networks on simulated seasons, backtest PICNN-MPC, "
            "FICNN-MPC, the thermostat and the oracle on five-day periods of the Payerne June "
            "2016 record and the Basel typical year (perfect and noisy forecasts, and with the "
            "room's events), and write DIR/results.json, DIR/results.md and one figure per "
            "period. Models and finished runs in DIR are reused."
        ),
    )
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--weather-dir", type=Path, default=DEFAULT_WEATHER_DIR,
                        help="folder with payerne_bsrn_2016-06_1min.csv and "
                        "basel_typical_year_1h.csv (default: %(default)s)")
    parser.add_argument("--days", type=int, default=5, help="days per period (default: 5)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the events, sensor faults and forecast errors (default: 0)")
    parser.add_argument("--workers", type=int, default=1, choices=(1, 2),
                        help="backtests in parallel (default: %(default)s)")
    parser.add_argument("--scenario", action="append", choices=tuple(SCENARIOS), default=None,
                        help="only this scenario (repeatable; default: all)")
    parser.add_argument("--period", action="append",
                        choices=PERIODS, default=None,
                        help="only this period (repeatable; default: all)")
    parser.add_argument("--controller", action="append", choices=CONTROLLERS, default=None,
                        help="only this controller (repeatable; default: "
                        f"{', '.join(DEFAULT_CONTROLLERS)}; the 24-hour horizons only when "
                        "named)")
    parser.add_argument("--solver", default=DEFAULT_SOLVER, choices=sorted(SOLVERS),
                        help="the MPCs' solver (default: %(default)s)")
    parser.add_argument("--planning-margin", type=float, default=DEFAULT_PLANNING_MARGIN_K,
                        metavar="K", help="the MPCs plan this far inside the comfort band "
                        "(default: %(default)s, the service's; 0 for the paper's problem)")
    parser.add_argument("--epochs", type=int, default=None,
                        help="training epochs (default: the paper's Table 1)")
    parser.add_argument("--training-days", type=int, default=None,
                        help="days of simulated training data per season (default: the season, "
                        "153 days cooling, 151 heating)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from service.backtest.catalogue import ExperimentConfig
    from service.backtest.experiment import run_experiment

    config = ExperimentConfig(out=args.out, weather_dir=args.weather_dir, days=args.days,
                              seed=args.seed, workers=args.workers, solver=args.solver,
                              planning_margin_k=args.planning_margin)
    if args.scenario:
        config = replace(config, scenarios=tuple(dict.fromkeys(args.scenario)))
    if args.period:
        config = replace(config, periods=tuple(dict.fromkeys(args.period)))
    if args.controller:
        config = replace(config, controllers=tuple(dict.fromkeys(args.controller)))
    if args.epochs is not None or args.training_days is not None:
        training = {season: replace(recipe, epochs=args.epochs,
                                    days=args.training_days or recipe.days)
                    for season, recipe in config.training.items()}
        config = replace(config, training=training)
    document = run_experiment(config)
    summary = [{k: t[k] for k in t if k not in ("energy",)} for t in document["targets"]]
    print(json.dumps(summary, indent=1))
    print(f"experiment: see {args.out / 'results.md'}", file=sys.stderr)
    return 0
