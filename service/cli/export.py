"""``icnn-mpc export``: a room's readings from the store as the measurement table.

The site's own data then trains its models: ``icnn-mpc train --data table.csv``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from models.signals import TABLE_COLUMNS
from models.timebase import format_utc, parse_utc
from service.cli import CommandError

FORMATS = ("{:.3f}", "{:.3f}", "{:.3f}", "{:.2f}", "{:.6f}")


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "export", help="write a room's stored readings as a measurement table (CSV)",
        description="Write the readings the controller stored for one room (20-minute rows) as "
        "the measurement table that train and cv read.")
    parser.add_argument("--store", required=True, type=Path, help="the controller's SQLite file")
    parser.add_argument("--room", required=True, help="room name")
    parser.add_argument("--out", required=True, type=Path, help="CSV to write")
    parser.add_argument("--since", default=None, metavar="ISO8601")
    parser.add_argument("--until", default=None, metavar="ISO8601")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from service.store import Store, StoreError

    if not args.store.is_file():
        raise CommandError(f"--store {args.store}: no such file")
    since = 0 if args.since is None else parse_utc(args.since)
    until = 2**62 if args.until is None else parse_utc(args.until)
    try:
        store = Store(args.store)
        rows = store.readings(args.room, since, until)
        known = store.rooms()
        store.close()
    except StoreError as exc:
        raise CommandError(str(exc)) from None
    if not rows:
        raise CommandError(f"no readings of room {args.room!r} in {args.store}"
                           f" (rooms there: {', '.join(known) or 'none'})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", encoding="utf-8", newline="") as handle:
        handle.write(",".join(TABLE_COLUMNS) + "\n")
        for row in rows:
            cells = [format_utc(row.time_s)]
            cells += [fmt.format(v) if math.isfinite(v) else ""
                      for fmt, v in zip(FORMATS, row.values(), strict=True)]
            handle.write(",".join(cells) + "\n")
    print(f"export: {len(rows)} rows of {args.room} from {format_utc(rows[0].time_s)} to "
          f"{format_utc(rows[-1].time_s)} -> {args.out}", file=sys.stderr)
    return 0
