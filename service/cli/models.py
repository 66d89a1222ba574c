"""``icnn-mpc models list|promote|rollback ROOM``: a commissioned room's versions, by hand.

Reads the store and the registry of ``--config`` (the file ``serve`` runs with). ``list``
prints every version of the room with the gate's verdict and figures and marks the live one
and the candidate; ``promote`` makes a version live (one the gate rejected only with
``--force``), ``rollback`` makes the previous live version live again. Both change the room's
lifecycle in the store with an audit event naming ``--actor``; a running ``serve`` takes the
change at its next cycle. ``--now`` gives the time of a site on a simulated clock.
"""

from __future__ import annotations

import argparse
import getpass
import json
import time
from pathlib import Path
from typing import Any

from models.errors import ConfigError
from models.timebase import format_utc, parse_utc
from service.cli import CommandError


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "models", help="list, promote or roll back a commissioned room's model versions",
        description="The model versions of a room that commissions itself, and which acts.")
    parser.add_argument("action", choices=("list", "promote", "rollback"))
    parser.add_argument("room")
    parser.add_argument("version", nargs="?", default=None, help="for promote")
    parser.add_argument("--config", required=True, type=Path, help="serve's TOML file")
    parser.add_argument("--force", action="store_true",
                        help="promote a version the gate rejected")
    parser.add_argument("--actor", default=None, help="who, for the audit (default: the user)")
    parser.add_argument("--now", default=None, metavar="ISO8601",
                        help="the site's time, for a simulated clock (default: now)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from service.commissioning import RoomCommissioning
    from service.config import load_settings
    from service.registry import Registry, summary
    from service.store import Store, StoreError

    settings = load_settings(args.config)
    room = next((r for r in settings.rooms if r.name == args.room), None)
    if room is None:
        raise CommandError(f"no room {args.room!r} in {args.config}")
    if not room.commissioned:
        raise CommandError(f"room {room.name} runs the models of its settings; it has no "
                           "versions")
    now = time.time() if args.now is None else float(parse_utc(args.now))
    actor = args.actor or f"cli:{getpass.getuser()}"
    try:
        store = Store(settings.store.path, busy_timeout_s=settings.store.busy_timeout_s)
    except StoreError as exc:
        raise CommandError(str(exc)) from None
    try:
        registry = Registry(settings.registry_path)
        lifecycle = RoomCommissioning(room, store, registry)
        lifecycle.sync(now)
        if args.action == "promote":
            if args.version is None:
                raise CommandError("promote needs a VERSION (see 'models list')")
            lifecycle.promote(args.version, now, actor, force=args.force)
        elif args.action == "rollback":
            lifecycle.rollback(now, actor)
        state = lifecycle.state
        stored = store.lifecycle(room.name) is not None
        out = {"room": room.name, "phase": state.phase,
               "since": format_utc(state.since_s) if stored else None,
               "reason": state.reason if stored else
               "no lifecycle stored yet: serve has not run this room",
               "live": state.live, "candidate": state.candidate,
               "previous": state.previous,
               "versions": summary(registry.versions(room.name), state.live, state.candidate)}
        print(json.dumps(out, indent=2))
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    except StoreError as exc:
        raise CommandError(str(exc)) from None
    finally:
        store.close()
    return 0
