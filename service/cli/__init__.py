"""The ``icnn-mpc`` command: one entry point, one sub-command per module in ``service.cli``.

Sub-command modules are imported lazily, so ``icnn-mpc sim-room --help`` does not import torch.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from models.errors import IcnnMpcError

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
}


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
            module = importlib.import_module(f"service.cli.{module_name}")
            module.register(subparsers)
        else:
            subparsers.add_parser(name, help=f"(run 'icnn-mpc {name} --help')")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in args_list if a in COMMANDS), None)
    parser = build_parser(selected)
    args = parser.parse_args(args_list)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # the scheduler logs every run of every job at INFO: once a minute per room is noise
    logging.getLogger("apscheduler").setLevel(logging.DEBUG if args.verbose else logging.WARNING)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.handler(args))
    except (CommandError, IcnnMpcError) as exc:
        print(f"icnn-mpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
