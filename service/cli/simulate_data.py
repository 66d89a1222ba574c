"""``icnn-mpc simulate-data``: measurement data from the simulated UMAR room.

Writes the measurement table (CSV) and, next to it, ``<name>.summary.json``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

from models.room.disturbances import DISTURBANCE_NAMES, Disturbances
from models.room.plant import RoomParameters
from models.room.simdata import (
    Excitation,
    SimulationConfig,
    simulate,
    summarize,
    summary_path,
    weather_for_simulation,
    write_measurement_csv,
    write_summary,
)
from models.timebase import format_utc, parse_utc

log = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "simulate-data",
        help="simulate measurement data of the UMAR room",
        description=(
            "Simulate the UMAR bedroom minute by minute under its thermostat, with exploratory "
            "valve excitation, and write the measurement table (CSV, timestamps at interval "
            "ends) plus a JSON summary next to it."
        ),
    )
    parser.add_argument("--out", required=True, type=Path, help="CSV file to write")
    parser.add_argument("--weather", type=Path, default=None,
                        help="weather CSV or EPW file (default: synthetic weather of the seed); "
                        "a full-year file repeats, a shorter one is shifted by whole years")
    parser.add_argument("--start", default="2021-06-01",
                        help="first day, ISO 8601 date or UTC date-time (default: %(default)s)")
    parser.add_argument("--days", type=float, default=30.0,
                        help="number of days (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    parser.add_argument("--resolution-minutes", type=int, choices=(1, 20), default=20,
                        help="row interval in minutes (default: %(default)s)")
    parser.add_argument("--room", type=Path, default=None,
                        help="room parameters, TOML or JSON (default: UMAR, see "
                        "deploy/room-umar.toml)")
    parser.add_argument("--mode", choices=("cooling", "heating", "auto"), default=None,
                        help="supply mode; auto: cooling season by date (default: the room "
                        "file's, auto)")
    parser.add_argument("--excitation", type=float, default=0.5, metavar="FRACTION",
                        help="share of the time with random valve duties (default: %(default)s)")
    parser.add_argument("--disturbance", action="append", default=[],
                        choices=(*DISTURBANCE_NAMES, "all"),
                        help="switch a disturbance on (repeatable)")
    parser.add_argument("--warmup-days", type=float, default=3.0,
                        help="days simulated before the first row (default: %(default)s)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    config = SimulationConfig(
        start_s=parse_utc(args.start),
        days=args.days,
        seed=args.seed,
        resolution_minutes=args.resolution_minutes,
        mode=args.mode,
        excitation=Excitation(fraction=args.excitation),
        disturbances=Disturbances.from_names(args.disturbance),
        warmup_days=args.warmup_days,
    )
    write_simulated_data(args.out, config, weather=args.weather, room=args.room)
    return 0


def write_simulated_data(
    out: Path, config: SimulationConfig, *, weather: Path | None = None, room: Path | None = None
) -> dict[str, Any]:
    """Simulate ``config`` and write the measurement table to ``out`` (CSV) and its summary
    beside it (``<name>.summary.json``); returns that summary.

    ``weather``: weather CSV or EPW file (None: the synthetic weather of the seed); ``room``:
    room parameters, TOML or JSON (None: UMAR).
    """
    wall_start = time.perf_counter()
    params = RoomParameters.from_file(room) if room else RoomParameters()
    series, source = weather_for_simulation(weather, config.start_s, config.end_s, config.seed)
    log.info("simulating %s to %s, weather %s", format_utc(config.start_s),
             format_utc(config.end_s), source)
    table = simulate(series, config, params)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_measurement_csv(table, out)
    wall_s = time.perf_counter() - wall_start
    summary = summarize(
        table,
        seed=config.seed,
        weather=source,
        mode=config.mode or params.mode,
        disturbances=list(config.disturbances.enabled),
        room=str(room) if room else "default",
        wall_time_s=round(wall_s, 2),
    )
    out_json = summary_path(out)
    write_summary(summary, out_json)
    log.info("wrote %d rows to %s and the summary to %s in %.1f s", len(table), out,
             out_json, wall_s)
    return summary
