"""The ``icnn-mpc`` command: one entry point, one sub-command per module in ``service.cli``.

Sub-command modules are imported lazily, so ``icnn-mpc sim-room --help`` does not import torch.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import Any

from models.errors import IcnnMpcError
from service.redact import (
    install_log_redaction,
    install_traceback_redaction,
    redact,
    secrets_from_environment,
)

#: sub-command name -> module in service.cli that implements it
COMMANDS: dict[str, str] = {
    "simulate-data": "simulate_data",
    "train": "train",
    "cv": "cv",
    "bench-solver": "bench_solver",
    "sim-room": "sim_room",
    "serve": "serve",
    "export": "export",
    "demo": "demo",
    "backtest": "backtest",
    "experiment": "experiment",
    "commission": "commission",
    "models": "models",
}


#: packages of the training install (the extra ``train``), absent from the serving image
TRAINING_PACKAGES = frozenset({"torch", "matplotlib"})


class CommandError(Exception):
    """A user-facing error: printed as one line, exit status 2, no traceback."""


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with ``selected`` only that sub-command's module is imported."""
    parser = argparse.ArgumentParser(
        prog="icnn-mpc",
        description="Building MPC with input convex neural networks.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        if selected is None or selected == name:
            try:
                module = importlib.import_module(f"service.cli.{module_name}")
            except ModuleNotFoundError as exc:
                if exc.name not in TRAINING_PACKAGES or selected is not None:
                    raise
                _needs_training_install(subparsers, name, exc.name)
                continue
            module.register(subparsers)
        else:
            subparsers.add_parser(name, help=f"(run 'icnn-mpc {name} --help')")
    return parser


def _needs_training_install(subparsers: Any, name: str, package: str) -> None:
    """List a sub-command whose packages this install lacks (the serving image has no torch)
    in the help; running it is refused by :func:`main` in one line."""
    subparsers.add_parser(name, help=f"(needs {package}: the training install)")


def _training_install_message(name: str, package: str) -> str:
    return (f"icnn-mpc {name}: error: needs {package}, which this install leaves out: install "
            "the project with its training extra (pip install '.[train]'), or run it in the "
            f"trainer service (docker compose run --rm trainer {name} ...)")


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in args_list if a in COMMANDS), None)
    try:
        parser = build_parser(selected)
    except ModuleNotFoundError as exc:
        if selected is None or exc.name not in TRAINING_PACKAGES:
            raise
        print(_training_install_message(selected, exc.name), file=sys.stderr)
        return 2
    args = parser.parse_args(args_list)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # the scheduler logs every run of every job at INFO: once a minute per room is noise
    logging.getLogger("apscheduler").setLevel(logging.DEBUG if args.verbose else logging.WARNING)
    secrets = secrets_from_environment()  # no log line and no error shows one
    install_log_redaction(secrets)
    install_traceback_redaction(secrets)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.handler(args))
    except (CommandError, IcnnMpcError) as exc:
        print(redact(f"icnn-mpc {args.command}: error: {exc}", secrets), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
