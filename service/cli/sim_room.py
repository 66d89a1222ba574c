"""``icnn-mpc sim-room``: the simulated UMAR room as an MQTT device.

Runs until SIGTERM or SIGINT, then disconnects cleanly (exit status 0).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from models.room.disturbances import DISTURBANCE_NAMES, Disturbances
from models.room.plant import RoomParameters
from models.weather.forecast import ForecastError
from service.cli import CommandError
from service.clock import add_clock_arguments, clock_from_args
from service.simroom.device import SimRoomDevice, SimRoomSettings, WeatherSource

log = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "sim-room",
        help="run the simulated room as an MQTT device",
        description=(
            "The simulated UMAR bedroom behind the MQTT contract: publishes its sensors every "
            "simulated minute and a retained 25-hour weather forecast every 20 minutes, executes "
            "valve/command as pulse-width modulation and falls back to its thermostat when no "
            "valid command is present."
        ),
    )
    parser.add_argument("--host", default="127.0.0.1", help="MQTT broker (default: %(default)s)")
    parser.add_argument("--port", type=int, default=1883, help="broker port (default: %(default)s)")
    parser.add_argument("--base", default="icnn-mpc/nest/umar",
                        help="base topic (default: %(default)s)")
    add_clock_arguments(parser)
    parser.add_argument("--weather", type=Path, default=None,
                        help="weather CSV or EPW file (default: synthetic weather of the seed)")
    parser.add_argument("--room", type=Path, default=None,
                        help="room parameters, TOML or JSON (default: UMAR)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    parser.add_argument("--disturbance", action="append", default=[],
                        choices=(*DISTURBANCE_NAMES, "all"),
                        help="switch a disturbance on (repeatable)")
    parser.add_argument("--publish-interval", type=int, default=60, metavar="SECONDS",
                        help="simulated seconds between sensor messages (default: %(default)s)")
    parser.add_argument("--forecast-temperature-error", type=float, default=0.0, metavar="K",
                        help="long-lead standard deviation of the forecast temperature error "
                        "(default: perfect forecast)")
    parser.add_argument("--forecast-irradiance-error", type=float, default=0.0, metavar="REL",
                        help="relative standard deviation of the forecast irradiance error")
    parser.add_argument("--warmup-days", type=float, default=1.0,
                        help="simulated days under the thermostat before the start "
                        "(default: %(default)s)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    settings = SimRoomSettings(
        host=args.host,
        port=args.port,
        base=args.base,
        publish_interval_s=args.publish_interval,
        forecast_error=ForecastError(temperature_std_k=args.forecast_temperature_error,
                                     irradiance_rel_std=args.forecast_irradiance_error),
        seed=args.seed,
        warmup_days=args.warmup_days,
    )
    device = SimRoomDevice(
        settings,
        clock_from_args(args),
        params=RoomParameters.from_file(args.room) if args.room else None,
        disturbances=Disturbances.from_names(args.disturbance),
        weather=WeatherSource(args.weather, args.seed),
    )
    stop = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        device.run(stop)
    except ConnectionError as exc:
        raise CommandError(str(exc)) from exc
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
