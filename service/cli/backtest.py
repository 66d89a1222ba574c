"""``icnn-mpc backtest``: a controller against the simulated room in accelerated time.

One process, no broker: the cycle code of ``serve`` (or the oracle) against the simulated room,
as fast as the machine allows; ``--start`` is the simulated start. Writes ``DIR/kpi.json``,
``DIR/minutes.csv``, ``DIR/cycles.csv`` and ``DIR/run.png`` (docs/backtest-and-experiment.md);
progress goes to stderr, the main figures to stdout as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.cli import CommandError

if TYPE_CHECKING:
    from models.control.decision import RoomModel
    from service.backtest.loop import BacktestRun, BacktestSpec
    from service.simroom.device import WeatherSource


def register(subparsers: Any) -> None:
    from models.control.solvers import DEFAULT_SOLVER, SOLVERS

    parser = subparsers.add_parser(
        "backtest",
        help="run a controller against the simulated room in accelerated time",
        description=(
            "Run the MPC (the cycle code of serve with its decision step), the thermostat or "
            "the oracle (the MPC problem solved exactly on the room's true dynamics and "
            "weather) against the simulated UMAR room, minute by minute, and write the "
            "closed-loop figures (kpi.json) and the plot (run.png)."
        ),
    )
    parser.add_argument("--controller", required=True,
                        choices=("mpc", "thermostat", "thermostat-fixed", "oracle",
                                 "commissioned"),
                        help="thermostat: the controller without a model (the band-following "
                        "thermostat); thermostat-fixed: the gateway's thermostat on one "
                        "setpoint all day, no controller; commissioned: a room without a "
                        "model that commissions itself from an empty store (store and model "
                        "versions in --out)")
    parser.add_argument("--forms", default=None, metavar="FORM[,FORM]",
                        help="commissioned: what the training jobs train (default: the "
                        "service's, armax and picnn-mass)")
    parser.add_argument("--min-days", dest="min_days", type=float, default=None,
                        help="commissioned: days of data before the first training job "
                        "(default: the service's, 7)")
    parser.add_argument("--model", action="append", default=[], metavar="FILE",
                        help="model artifact (repeatable: a 20-minute and a 180-minute model for "
                        "the paper's horizon); needed by mpc, sets the oracle's horizon")
    parser.add_argument("--room", type=Path, default=None,
                        help="room parameters, TOML or JSON (default: UMAR)")
    parser.add_argument("--weather", type=Path, default=None,
                        help="weather CSV or EPW file (default: synthetic weather of --seed)")
    parser.add_argument("--start", "--clock-start", dest="start", required=True,
                        help="first simulated instant, ISO 8601 date or UTC date-time on the "
                        "20-minute grid")
    parser.add_argument("--days", type=float, required=True, help="simulated days")
    parser.add_argument("--events", action="store_true",
                        help="blinds opened by wind, lost actuator connection, sensor noise and "
                        "dropouts")
    parser.add_argument("--forecast", choices=("perfect", "noisy", "persistence"),
                        default="perfect", help="weather forecast (default: %(default)s)")
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of events, sensor faults, forecast error and synthetic "
                        "weather (default: %(default)s)")
    parser.add_argument("--warmup-days", type=float, default=2.0,
                        help="days under the thermostat before the start (default: %(default)s)")
    parser.add_argument("--max-heat-kwh", type=float, default=None,
                        help="panel capacity per 20-minute period, kWh (default: the service's "
                        "room default, 0.25; `experiment` takes it from the training data)")
    parser.add_argument("--steps", default=None,
                        help="steps per model, e.g. '20:3,180:2' (default: the paper's)")
    parser.add_argument("--solver", default=DEFAULT_SOLVER, choices=sorted(SOLVERS),
                        help="MPC solver (default: %(default)s, the project's)")
    parser.add_argument("--oracle-pwm-period", type=int, default=60, metavar="SECONDS",
                        help="pulse-width period of the oracle's commands (default: %(default)s; "
                        "the MPC's is --pwm-period)")
    parser.add_argument("--pwm-period", dest="pwm_period_s", type=int, default=None,
                        metavar="SECONDS", help="pulse-width period of the MPC's commands "
                        "(default: the service's room default, 1200)")
    parser.add_argument("--planning-margin", dest="planning_margin_k", type=float, default=None,
                        metavar="K", help="the MPC plans this far inside the comfort band "
                        "(default: the service's room default, 0.2; 0 for the paper's problem)")
    parser.add_argument("--comfort-watchdog", dest="comfort_watchdog_kh", type=float,
                        default=None, metavar="KH", help="the comfort watchdog's budget, K h per "
                        "24 h (default: the service's room default, 2.0; 0 turns it off, as in "
                        "the paper)")
    parser.add_argument("--safety-floor", dest="safety_floor", choices=("on", "off"),
                        default=None, help="the MPC's safety floor (default: the service's "
                        "room default, on)")
    parser.add_argument("--shortfall-memory", dest="shortfall_memory_h", type=float,
                        default=None, metavar="H", help="how long after the panels fell short "
                        "the floor keeps the thermostat's duty, h (default: the service's room "
                        "default, 48; 0: not at all)")
    parser.add_argument("--offset-correction", dest="offset_correction",
                        choices=("off", "constant", "integrating"), default=None,
                        help="offset-free planning from the model's recent one-step errors "
                        "(default: the service's room default, off)")
    for flag, key, default in (("--input-weight", "R", 1.0), ("--slack-weight", "lambda", 100.0),
                               ("--slack-linear-weight", "mu", 1000.0)):
        parser.add_argument(flag, type=float, default=None,
                            help=f"the MPC's (and the oracle's) {key} (default: {default:g})")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from models.room.plant import RoomParameters
    from models.timebase import parse_utc
    from service.backtest.kpi import KPI_KEYS
    from service.backtest.loop import BacktestSpec
    from service.config import RoomSettings
    from service.runtime import load_room_model
    from service.simroom.device import WeatherSource

    if args.controller == "mpc" and not args.model:
        raise CommandError("--controller mpc needs --model FILE (a 20- and a 180-minute model)")
    room_fields: dict[str, Any] = {"name": "room", "models": args.model, "steps": args.steps,
                                   "solver": args.solver}
    for key in ("max_heat_kwh", "input_weight", "slack_weight", "slack_linear_weight",
                "pwm_period_s", "planning_margin_k", "comfort_watchdog_kh",
                "offset_correction", "shortfall_memory_h"):
        if getattr(args, key) is not None:
            room_fields[key] = getattr(args, key)
    if args.safety_floor is not None:
        room_fields["safety_floor"] = args.safety_floor == "on"
    commissioned = args.controller == "commissioned"
    if commissioned:
        if args.model:
            raise CommandError("--controller commissioned trains its own models; leave out "
                               "--model")
        c: dict[str, Any] = {}
        if args.forms is not None:
            c["forms"] = [f.strip() for f in args.forms.split(",") if f.strip()]
        if args.min_days is not None:
            c["min_days"] = args.min_days
            c["holdout_days"] = min(2.0, args.min_days / 2.0)
        room_fields["commissioning"] = c
    elif args.forms is not None or args.min_days is not None:
        raise CommandError("--forms and --min-days belong to --controller commissioned")
    try:
        room = RoomSettings(**room_fields)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "room"
        raise CommandError(f"{where}: {err['msg']} (got {err.get('input')!r})") from None
    model = load_room_model(room) if args.model else None
    spec = BacktestSpec(
        controller=args.controller, start_s=parse_utc(args.start), days=args.days, room=room,
        params=RoomParameters.from_file(args.room) if args.room else RoomParameters(),
        forecast=args.forecast, events=args.events, seed=args.seed,
        warmup_days=args.warmup_days, oracle_pwm_period_s=args.oracle_pwm_period,
        registry=args.out / "models" if commissioned else None)
    weather = WeatherSource(args.weather, args.seed)
    kpi = backtest_to(spec, weather, model, args.out, label=args.controller,
                      extra={"weather": weather.description},
                      store_path=args.out / "store.sqlite" if commissioned else None)
    print(json.dumps({k: kpi[k] for k in KPI_KEYS}, indent=2))
    print(f"backtest: wrote {args.out / 'kpi.json'} and {args.out / 'run.png'}", file=sys.stderr)
    return 0


def backtest_to(spec: BacktestSpec, weather: WeatherSource, model: RoomModel | None, out: Path,
                *, label: str, extra: dict[str, Any] | None = None,
                store_path: Path | None = None) -> dict[str, Any]:
    """Run one backtest with progress on stderr and write its outputs into ``out``
    (``store_path``: keep the controller's store there, else a temporary file)."""
    from service.backtest.figures import plot_run
    from service.backtest.kpi import closed_loop_figures, write_outputs
    from service.backtest.loop import run_backtest

    def progress(done: int, total: int, partial: BacktestRun) -> None:
        k = closed_loop_figures(partial)
        print(f"backtest {label}: day {done / 1440:.1f}/{total / 1440:.1f}: violation "
              f"{k['comfort_violation_kh']:.2f} Kh, cooling {k['cooling_energy_kwh']:.2f} kWh, "
              f"heating {k['heating_energy_kwh']:.2f} kWh, fallback {k['fallback_fraction']}, "
              f"solve p95 {k['solve_time_ms']['p95']} ms", file=sys.stderr, flush=True)

    if store_path is not None:
        out.mkdir(parents=True, exist_ok=True)
        store_path.unlink(missing_ok=True)  # from an empty store
    result = run_backtest(spec, weather, model, progress=progress, store_path=store_path)
    kpi = write_outputs(result, out, extra)
    plot_run(result, kpi, out / "run.png", label)
    return kpi
