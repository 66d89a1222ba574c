"""The controller's store: one SQLite file in WAL mode.

What it keeps, per room:

- ``readings``: the accepted readings on the 20-minute grid, one row per grid instant, the
  measurement table of the design notes (so ``icnn-mpc export`` writes the site's training data);
- ``decisions``: every cycle's decision (mode, reason, duty, seq, solver status, solve time, the
  plan as JSON);
- ``overrides``: the override in force; ``audit``: every override event (when, why, from where);
- ``state``: small values that must survive a restart, e.g. the sequence-number high-water mark.

Durability: the controller writes a cycle's reading and decision in one transaction, once per
cycle; WAL with ``synchronous=NORMAL`` keeps every committed transaction through a crash of the
process (``kill -9``); only a power loss can take the last ones. Sequence numbers are handed out
in blocks whose end is committed before the first of them is used, so a restarted controller
never repeats a ``seq`` (it may skip some).

Every method raises :class:`StoreError` (one line) on a database failure; the controller counts
it, shows it and carries on publishing safe commands.

Failures (a database locked by another process, a full disk):

- a write waits at most ``busy_timeout_s`` for a lock; after a failed write, writes fail at once
  for :data:`RETRY_AFTER_S` (wall clock) instead of each waiting again, so a hundred rooms do not
  queue behind one lock, one timeout each;
- a cycle that cannot be written is kept in memory (at most :data:`MAX_PENDING_CYCLES`, the oldest
  dropped first and counted) and written, in order, with the next cycle that succeeds: a store
  that comes back loses nothing of what the controller did meanwhile;
- what was committed before stays committed (every write is one transaction).
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from models.signals import SENSOR_NAMES

SCHEMA_VERSION = 1
SEQ_BLOCK = 256
#: after a failed write, further writes fail at once for this long, s (wall clock)
RETRY_AFTER_S = 5.0
#: cycles kept in memory while the database fails
MAX_PENDING_CYCLES = 10000

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS readings (
    room TEXT NOT NULL, time_s INTEGER NOT NULL,
    {", ".join(f"{n} REAL" for n in SENSOR_NAMES)},
    PRIMARY KEY (room, time_s)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS decisions (
    id INTEGER PRIMARY KEY, room TEXT NOT NULL, time_s INTEGER NOT NULL, mode TEXT NOT NULL,
    reason TEXT NOT NULL, duty REAL NOT NULL, seq INTEGER, solver TEXT, status TEXT,
    solve_time_ms REAL, degraded TEXT, plan TEXT
);
CREATE INDEX IF NOT EXISTS decisions_room_time ON decisions (room, time_s);
CREATE TABLE IF NOT EXISTS overrides (
    room TEXT PRIMARY KEY, since_s REAL NOT NULL, until_s REAL, reason TEXT NOT NULL,
    actor TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY, time_s REAL NOT NULL, room TEXT NOT NULL, event TEXT NOT NULL,
    reason TEXT, until_s REAL, actor TEXT
);
CREATE TABLE IF NOT EXISTS state (
    room TEXT NOT NULL, key TEXT NOT NULL, value TEXT NOT NULL, PRIMARY KEY (room, key)
) WITHOUT ROWID;
"""


class StoreError(Exception):
    """The database failed (locked, full, corrupt, unwritable); the message says how."""


@dataclass(frozen=True)
class GridRow:
    """One room's readings at a grid instant (the measurement table's row); NaN = missing."""

    time_s: int
    room_temperature: float = math.nan
    neighbor_temperature: float = math.nan
    ambient_temperature: float = math.nan
    solar_irradiance: float = math.nan
    heat_energy: float = math.nan

    def values(self) -> tuple[float, ...]:
        return tuple(getattr(self, n) for n in SENSOR_NAMES)


@dataclass(frozen=True)
class DecisionRecord:
    room: str
    time_s: int
    mode: str
    reason: str
    duty: float
    seq: int | None
    solver: str | None = None
    status: str | None = None
    solve_time_ms: float | None = None
    degraded: str | None = None
    plan: dict[str, Any] | None = None


@dataclass(frozen=True)
class Override:
    room: str
    since_s: float
    until_s: float | None
    reason: str
    actor: str


def _decision(r: Sequence[Any]) -> DecisionRecord:
    return DecisionRecord(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9],
                          None if r[10] is None else json.loads(r[10]))


def _nullable(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


class Store:
    """The SQLite store; thread-safe (one connection, one lock).

    Parameters
    ----------
    path : the database file (created with its folder if missing)
    max_page_count : SQLite's limit on the file's pages; tests simulate a full disk with it
    busy_timeout_s : how long a write waits for a lock held by another connection, s
    retry_after_s : after a failed write, writes fail at once for this long, s
    """

    def __init__(self, path: str | Path, *, max_page_count: int | None = None,
                 busy_timeout_s: float = 2.0, retry_after_s: float = RETRY_AFTER_S) -> None:
        self.path = Path(path)
        self.retry_after_s = retry_after_s
        self._lock = threading.RLock()
        self._failed_at: float | None = None
        self._failure = ""
        self._pending: deque[tuple[str, GridRow | None, DecisionRecord | None]] = deque()
        #: cycles dropped from the pending queue because it was full
        self.dropped_cycles = 0
        try:
            if str(path) != ":memory:":
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(path), check_same_thread=False,
                                       timeout=busy_timeout_s, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("PRAGMA foreign_keys=ON")
            if max_page_count is not None:  # tests simulate a full disk with it
                self._db.execute(f"PRAGMA max_page_count={int(max_page_count)}")
            self._db.executescript(_SCHEMA)
            row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
            if row is None:
                self._db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
            elif int(row[0]) != SCHEMA_VERSION:
                raise StoreError(f"store {path}: schema version {row[0]}, this version reads "
                                 f"{SCHEMA_VERSION}")
        except (sqlite3.Error, OSError) as exc:
            raise StoreError(f"store {path}: {exc}") from None

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._failed_at is not None:
                waited = time.monotonic() - self._failed_at
                if waited < self.retry_after_s:
                    raise StoreError(f"{self._failure} (next try in "
                                     f"{self.retry_after_s - waited:.1f} s)")
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    yield self._db
                except BaseException:
                    # SQLite has already rolled back after some errors (a full disk): an
                    # unconditional ROLLBACK would raise and hide the error that matters
                    if self._db.in_transaction:
                        self._db.execute("ROLLBACK")
                    raise
                self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                if self._db.in_transaction:
                    try:
                        self._db.execute("ROLLBACK")
                    except sqlite3.Error:
                        pass
                self._failed_at = time.monotonic()
                self._failure = f"store {self.path}: {exc}"
                raise StoreError(self._failure) from None
            self._failed_at = None

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[Any]:
        with self._lock:
            try:
                return self._db.execute(sql, args).fetchall()
            except sqlite3.Error as exc:
                raise StoreError(f"store {self.path}: {exc}") from None

    # -- a cycle ---------------------------------------------------------------------------
    def record_cycle(self, room: str, row: GridRow | None, decision: DecisionRecord | None) -> None:
        """The cycle's grid row and decision, in one transaction with any cycles still pending.

        On StoreError the cycle stays pending (see the module docstring).
        """
        with self._lock:
            self._pending.append((room, row, decision))
            while len(self._pending) > MAX_PENDING_CYCLES:
                self._pending.popleft()
                self.dropped_cycles += 1
            with self._transaction() as db:
                for pending_room, pending_row, pending_decision in self._pending:
                    self._insert_cycle(db, pending_room, pending_row, pending_decision)
            self._pending.clear()

    @property
    def pending_cycles(self) -> int:
        """Cycles waiting in memory for the database to accept them."""
        return len(self._pending)

    def _insert_cycle(self, db: sqlite3.Connection, room: str, row: GridRow | None,
                      decision: DecisionRecord | None) -> None:
        if row is not None:
            db.execute(
                f"INSERT OR REPLACE INTO readings VALUES (?, ?, {', '.join('?' * 5)})",
                (room, int(row.time_s), *(_nullable(v) for v in row.values())),
            )
        if decision is not None:
            self._insert_decision(db, decision)

    @staticmethod
    def _insert_decision(db: sqlite3.Connection, d: DecisionRecord) -> None:
        db.execute(
            "INSERT INTO decisions (room, time_s, mode, reason, duty, seq, solver, status, "
            "solve_time_ms, degraded, plan) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (d.room, d.time_s, d.mode, d.reason, d.duty, d.seq, d.solver, d.status,
             d.solve_time_ms, d.degraded,
             None if d.plan is None else json.dumps(d.plan, allow_nan=False)),
        )

    def readings(self, room: str, since_s: int, until_s: int) -> list[GridRow]:
        """Grid rows with since_s <= time_s <= until_s, oldest first."""
        rows = self._query(
            "SELECT time_s, room_temperature, neighbor_temperature, ambient_temperature, "
            "solar_irradiance, heat_energy FROM readings WHERE room = ? AND time_s BETWEEN ? AND ?"
            " ORDER BY time_s", (room, int(since_s), int(until_s)))
        return [GridRow(int(r[0]), *(_nan(v) for v in r[1:])) for r in rows]

    def decisions(self, room: str, since_s: int, until_s: int,
                  limit: int = 10000) -> list[DecisionRecord]:
        rows = self._query(
            "SELECT room, time_s, mode, reason, duty, seq, solver, status, solve_time_ms, "
            "degraded, plan FROM decisions WHERE room = ? AND time_s BETWEEN ? AND ? "
            "ORDER BY time_s, id LIMIT ?", (room, int(since_s), int(until_s), int(limit)))
        return [_decision(r) for r in rows]

    def last_decision(self, room: str) -> DecisionRecord | None:
        rows = self._query(
            "SELECT room, time_s, mode, reason, duty, seq, solver, status, solve_time_ms, "
            "degraded, plan FROM decisions WHERE room = ? ORDER BY time_s DESC, id DESC LIMIT 1",
            (room,))
        if not rows:
            return None
        return _decision(rows[0])

    # -- sequence numbers ------------------------------------------------------------------
    def reserve_seq(self, room: str, block: int = SEQ_BLOCK, at_least: int = 0) -> tuple[int, int]:
        """A block [first, end) of sequence numbers no earlier or later call hands out, starting
        at ``at_least`` or later (numbers the controller knows were used elsewhere, e.g. the
        device's retained command)."""
        with self._transaction() as db:
            row = db.execute("SELECT value FROM state WHERE room = ? AND key = 'seq_end'",
                             (room,)).fetchone()
            first = max(int(row[0]) if row else 0, at_least)
            db.execute("INSERT OR REPLACE INTO state VALUES (?, 'seq_end', ?)",
                       (room, str(first + block)))
        return first, first + block

    def seq_end(self, room: str) -> int:
        """The end of the last block handed out (a read: it works while writes fail)."""
        rows = self._query("SELECT value FROM state WHERE room = ? AND key = 'seq_end'", (room,))
        return int(rows[0][0]) if rows else 0

    # -- overrides and audit -----------------------------------------------------------------
    def set_override(self, override: Override, now_s: float) -> None:
        with self._transaction() as db:
            db.execute("INSERT OR REPLACE INTO overrides VALUES (?, ?, ?, ?, ?)",
                       (override.room, override.since_s, override.until_s, override.reason,
                        override.actor))
            db.execute("INSERT INTO audit (time_s, room, event, reason, until_s, actor) "
                       "VALUES (?, ?, 'override set', ?, ?, ?)",
                       (now_s, override.room, override.reason, override.until_s, override.actor))

    def clear_override(self, room: str, now_s: float, event: str, actor: str) -> bool:
        """End the room's override (``event``: 'override ended' or 'override expired')."""
        with self._transaction() as db:
            cursor = db.execute("DELETE FROM overrides WHERE room = ?", (room,))
            if cursor.rowcount:
                db.execute("INSERT INTO audit (time_s, room, event, actor) VALUES (?, ?, ?, ?)",
                           (now_s, room, event, actor))
            return cursor.rowcount > 0

    def overrides(self) -> dict[str, Override]:
        rows = self._query("SELECT room, since_s, until_s, reason, actor FROM overrides")
        return {r[0]: Override(*r) for r in rows}

    def audit(self, room: str | None = None, limit: int = 100) -> list[dict[str, Any]]:
        sql = "SELECT time_s, room, event, reason, until_s, actor FROM audit"
        args: list[Any] = []
        if room is not None:
            sql += " WHERE room = ?"
            args.append(room)
        rows = self._query(sql + " ORDER BY id DESC LIMIT ?", [*args, int(limit)])
        keys = ("time_s", "room", "event", "reason", "until_s", "actor")
        return [dict(zip(keys, r, strict=True)) for r in rows]

    # -- maintenance ---------------------------------------------------------------------------
    def prune(self, before_s: float) -> int:
        """Delete readings and decisions older than ``before_s``; returns the rows deleted."""
        with self._transaction() as db:
            n = db.execute("DELETE FROM readings WHERE time_s < ?", (before_s,)).rowcount
            n += db.execute("DELETE FROM decisions WHERE time_s < ?", (before_s,)).rowcount
            n += db.execute("DELETE FROM audit WHERE time_s < ?", (before_s,)).rowcount
        return int(n)

    def writable(self) -> bool:
        """Whether a write transaction can be made now (for ``/ready``)."""
        try:
            with self._transaction() as db:
                db.execute("INSERT OR REPLACE INTO meta VALUES ('probe', '1')")
            return True
        except StoreError:
            return False

    def rooms(self) -> list[str]:
        return [r[0] for r in self._query("SELECT DISTINCT room FROM readings ORDER BY room")]
