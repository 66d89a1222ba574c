"""``icnn-mpc serve``: the live controller (scheduler, MQTT, REST API) of one site.

Runs until SIGTERM or SIGINT (clean stop: every room and the site marked offline). SIGHUP
reloads the model artifacts, each checked before it replaces the one in use.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
from collections.abc import Iterator
from types import FrameType
from typing import TYPE_CHECKING, Any

from service.cli import CommandError
from service.clock import add_clock_arguments, clock_from_args

if TYPE_CHECKING:
    import uvicorn

    from service.config import ApiSettings

log = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="run the live controller: MPC every 20 minutes, REST API, MQTT",
        description=(
            "Controls the rooms of the configuration: every 20 minutes it reads sensors and the "
            "weather forecast over MQTT, solves the MPC with the rooms' ICNN models and publishes "
            "a valve duty cycle; the thermostat decides when it cannot. Settings come from the "
            "TOML file and ICNN_MPC_* environment variables (secrets only from the environment)."
        ),
    )
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="TOML configuration (see deploy/controller.example.toml)")
    add_clock_arguments(parser)
    parser.set_defaults(handler=run)


class _Server:
    """uvicorn's server, stopped by SIGTERM or SIGINT with exit status 0.

    uvicorn re-raises a captured signal once it has shut down, so the process would end by the
    signal; a controller stopped on purpose should say it stopped cleanly.
    """

    def __init__(self, config: Any) -> None:
        import uvicorn

        class Server(uvicorn.Server):
            @contextlib.contextmanager
            def capture_signals(self) -> Iterator[None]:
                def stop(signum: int, frame: FrameType | None) -> None:
                    log.info("received %s: stopping", signal.Signals(signum).name)
                    self.should_exit = True

                previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
                try:
                    yield
                finally:
                    for s, handler in previous.items():
                        signal.signal(s, handler)

        self.server = Server(config)

    @property
    def started(self) -> bool:
        return bool(self.server.started)

    def run(self) -> None:
        self.server.run()


def uvicorn_config(app: Any, api: ApiSettings) -> uvicorn.Config:
    """uvicorn's configuration of the API: ``X-Forwarded-For`` and ``X-Forwarded-Proto`` are
    taken from the peers of ``api.trusted_proxies`` alone, and from none by default (uvicorn's
    own default trusts 127.0.0.1 and its ``FORWARDED_ALLOW_IPS``: a local caller could then
    name any address, past the token limiter and into the audit)."""
    import uvicorn

    trusted = list(api.trusted_proxies)
    return uvicorn.Config(app, host=api.host, port=api.port, log_config=None, access_log=False,
                          lifespan="on", proxy_headers=bool(trusted),
                          forwarded_allow_ips=trusted or [])


def run(args: argparse.Namespace) -> int:
    from service.api.app import create_app
    from service.config import load_settings
    from service.runtime import Runtime

    settings = load_settings(args.config)
    clock = clock_from_args(args)
    if not settings.rooms:
        raise CommandError("the configuration names no room ([[rooms]] in the TOML file)")
    runtime = Runtime.create(settings, clock)
    server = _Server(uvicorn_config(create_app(runtime), settings.api))
    if clock.speed > 1:  # in accelerated time a skipped minute run is expected, not news
        logging.getLogger("apscheduler.scheduler").setLevel(logging.ERROR)

    def reload(signum: int, frame: FrameType | None) -> None:
        log.info("SIGHUP: reloading the model artifacts")
        runtime.reload_models()

    signal.signal(signal.SIGHUP, reload)
    log.info("serving %d rooms of site %s on http://%s:%d", len(settings.rooms), settings.site,
             settings.api.host, settings.api.port)
    server.run()
    if not server.started:
        raise CommandError(f"the API could not start on {settings.api.host}:{settings.api.port} "
                           "(port in use?)")
    return 0
