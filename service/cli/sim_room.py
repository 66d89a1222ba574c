"""``icnn-mpc sim-room``: the simulated UMAR room as an MQTT device.

Runs until SIGTERM or SIGINT, then disconnects cleanly (exit status 0).

A broker with password authentication: ``--username`` names the user; the password comes from
the environment, never from the command line (where every user of the machine could read it):
``ICNN_MPC_MQTT_PASSWORD`` holds it, or ``ICNN_MPC_MQTT_PASSWORD_FILE`` names a file that holds
it (a compose or docker secret under ``/run/secrets/``), the same variables as ``serve``.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
from collections.abc import Mapping
from pathlib import Path
from types import FrameType
from typing import Any

from models.files import FileTooLarge, read_bounded
from models.room.disturbances import DISTURBANCE_NAMES, Disturbances
from models.room.plant import RoomParameters
from models.weather.forecast import ForecastError
from service.cli import CommandError
from service.clock import add_clock_arguments, clock_from_args
from service.redact import MAX_SECRET_FILE_BYTES
from service.simroom.device import SimRoomDevice, SimRoomSettings, WeatherSource

log = logging.getLogger(__name__)

PASSWORD_VARIABLE = "ICNN_MPC_MQTT_PASSWORD"
PASSWORD_FILE_VARIABLE = "ICNN_MPC_MQTT_PASSWORD_FILE"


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
    parser.add_argument("--username", default=None,
                        help=f"broker user name; the password comes from the environment: "
                        f"{PASSWORD_VARIABLE}, or {PASSWORD_FILE_VARIABLE} naming a file")
    parser.add_argument("--tls", action="store_true",
                        help="connect over TLS, verifying the broker's certificate and name")
    parser.add_argument("--ca-file", type=Path, default=None,
                        help="certificate authority of the broker's certificate (implies --tls; "
                        "default: the system's)")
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


def mqtt_password(environ: Mapping[str, str]) -> str | None:
    """The broker password from ``ICNN_MPC_MQTT_PASSWORD`` or the file named by
    ``ICNN_MPC_MQTT_PASSWORD_FILE`` (its content less one trailing newline); None when neither
    is set. An empty variable counts as unset. Errors name the variable and the file, never the
    content."""
    value = environ.get(PASSWORD_VARIABLE) or None
    path = environ.get(PASSWORD_FILE_VARIABLE) or None
    if value is not None and path is not None:
        raise CommandError(f"set only one of {PASSWORD_VARIABLE} and {PASSWORD_FILE_VARIABLE}")
    if path is None:
        return value
    try:
        text = read_bounded(path, MAX_SECRET_FILE_BYTES).decode("utf-8")
    except FileTooLarge as exc:
        raise CommandError(f"{PASSWORD_FILE_VARIABLE}: cannot read {path}: {exc}") from None
    except OSError as exc:
        raise CommandError(f"{PASSWORD_FILE_VARIABLE}: cannot read {path}: "
                           f"{exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise CommandError(f"{PASSWORD_FILE_VARIABLE}: {path} is not UTF-8 text") from None
    text = text.removesuffix("\n").removesuffix("\r")
    if not text:
        raise CommandError(f"{PASSWORD_FILE_VARIABLE}: {path} is empty")
    return text


def run(args: argparse.Namespace) -> int:
    password = mqtt_password(os.environ)
    if password is not None and args.username is None:
        raise CommandError(f"a broker password is set ({PASSWORD_VARIABLE} or "
                           f"{PASSWORD_FILE_VARIABLE}) but no --username")
    settings = SimRoomSettings(
        host=args.host,
        port=args.port,
        base=args.base,
        username=args.username,
        password=password,
        tls=args.tls or args.ca_file is not None,
        ca_file=args.ca_file,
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
