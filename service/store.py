"""The controller's store: one SQLite file in WAL mode.

Per room: ``readings`` (the accepted readings on the 20-minute grid, the measurement table of
:data:`models.signals.TABLE_COLUMNS`, which ``icnn-mpc export`` writes), ``decisions`` (every
cycle's mode, reason, duty, seq, solver status, solve time and plan), ``overrides`` and ``audit``
(the override in force; every override event: when, why, from where) and ``state`` (what must
survive a restart, e.g. the sequence-number high-water mark).

Guarantees: a cycle's reading and decision are one transaction, kept through a crash of the
process (WAL, ``synchronous=NORMAL``; a power loss may take the last ones); ``seq`` blocks are
committed before their first number is used, so a restart never repeats a ``seq``. Every
failure is one :class:`StoreError`. A cycle that cannot be written stays pending in memory (at
most :data:`MAX_PENDING_CYCLES`, the oldest dropped and counted) and is written in order with
the next cycle that succeeds; after a failed write, writes fail at once for
:data:`RETRY_AFTER_S` (so rooms do not queue behind one lock); a pending reading or decision
whose own content the database refuses is dropped alone and counted
(:attr:`Store.rejected_cycles`).
"""

from __future__ import annotations

import json
import logging
import math
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, get_origin, get_type_hints

from models.control.decision import FALLBACK_KINDS, DecisionKind, Plan
from models.signals import SENSOR_NAMES
from service.topics import SEQ_LIMIT

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
SEQ_BLOCK = 256
#: after a failed write, further writes fail at once for this long, s (wall clock)
RETRY_AFTER_S = 5.0
#: cycles kept in memory while the database fails
MAX_PENDING_CYCLES = 10000
#: what a read can raise: the database's errors, and a parameter it cannot bind
_READ_FAILURES = (sqlite3.Error, OverflowError, ValueError, TypeError)
#: what a cycle's own content can raise on insert (the database is fine, the row is not)
_UNRECORDABLE = (OverflowError, ValueError, TypeError, sqlite3.InterfaceError,
                 sqlite3.IntegrityError, sqlite3.DataError)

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
    solve_time_ms REAL, degraded TEXT, plan TEXT, kind TEXT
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
    """One recorded cycle; ``kind`` is a :class:`models.control.decision.DecisionKind` value
    (what decided), ``reason`` its prose; ``plan`` the MPC's solve, kept as the JSON of its
    fields (:func:`_plan_json`)."""

    room: str
    time_s: int
    kind: str
    reason: str
    duty: float
    seq: int | None
    solver: str | None = None
    status: str | None = None
    solve_time_ms: float | None = None
    degraded: str | None = None
    plan: Plan | None = None

    def __post_init__(self) -> None:
        DecisionKind(self.kind)  # ValueError for a kind the controller does not have

    @property
    def mode(self) -> str:
        """The command's mode: ``mpc`` or ``thermostat``."""
        return DecisionKind(self.kind).mode


def _kind_of_version_1(mode: str, reason: str) -> str:
    """A decision's kind from what schema 1 recorded (:meth:`Store._migrate_from_1`)."""
    if mode == "mpc":
        kind = DecisionKind.SUPPLY_OFF if reason.startswith("supply off") else DecisionKind.MPC
        return kind.value
    head = reason.split(":", 1)[0].strip().replace(" ", "_")
    return next((k.value for k in FALLBACK_KINDS if head.startswith(k.value)),
                DecisionKind.ERROR.value)


@dataclass(frozen=True)
class Override:
    room: str
    since_s: float
    until_s: float | None
    reason: str
    actor: str


@dataclass(frozen=True)
class AuditEvent:
    """One override event: when (UTC epoch seconds), which room, what (``override set``,
    ``override ended``, ``override expired``), why and until when (an override set; None
    otherwise), and who (the client address, or ``expiry``)."""

    time_s: float
    room: str
    event: str
    reason: str | None
    until_s: float | None
    actor: str | None


def _plan_json(plan: Plan) -> str:
    """The plan as the store keeps it: a JSON object of its fields (sequences as arrays);
    raises ValueError where a number is not finite."""
    return json.dumps(asdict(plan), allow_nan=False)


def _json_kind(annotation: object) -> type | tuple[type, ...]:
    """What JSON gives for a field of this annotation: a tuple (an array), str, or a number."""
    if get_origin(annotation) is tuple:
        return tuple
    return str if annotation is str else (int, float)


#: each field of a plan and the JSON kind of its value, resolved once
_PLAN_FIELD_KINDS: dict[str, type | tuple[type, ...]] = {
    name: _json_kind(annotation) for name, annotation in get_type_hints(Plan).items()}


def _plan_from_json(text: str) -> Plan:
    """A plan the store kept (:func:`_plan_json`); one recorded before a field existed gets
    that field's default (``supply_mode`` before it was recorded: ``""``), and a field that a
    later version recorded is left out. ValueError or TypeError where it is not such a plan."""
    document = json.loads(text)
    if not isinstance(document, dict):
        raise ValueError(f"a plan is a JSON object, got {type(document).__name__}")
    values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                              for k, v in document.items() if k in _PLAN_FIELD_KINDS}
    for key, value in values.items():
        kind = _PLAN_FIELD_KINDS[key]
        if kind is tuple:
            ok = isinstance(value, tuple) and all(_is_number(x) for x in value)
        elif kind is str:
            ok = isinstance(value, str)
        else:
            ok = _is_number(value)
        if not ok:
            raise ValueError(f"plan field {key!r}: {str(value)[:40]!r} is not of its kind")
    return Plan(**values)


def _is_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _decision(r: Sequence[Any]) -> DecisionRecord:
    """A decision row; a plan that cannot be read is logged and left out (the decision
    stands: what went out is the row's own duty)."""
    plan = None
    if r[10] is not None:
        try:
            plan = _plan_from_json(r[10])
        except (ValueError, TypeError) as exc:
            log.warning("store: the plan of room %s at %s is unreadable, left out: %s",
                        r[0], r[1], str(exc)[:200])
    return DecisionRecord(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], plan)


def _nullable(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


class Store:
    """The SQLite store; thread-safe (one connection, one lock).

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
        #: readings and decisions dropped because the database could not take their content
        self.rejected_cycles = 0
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
            elif int(row[0]) == 1:
                self._migrate_from_1()
            elif int(row[0]) != SCHEMA_VERSION:
                raise StoreError(f"store {path}: schema version {row[0]}, this version reads "
                                 f"{SCHEMA_VERSION}")
        except (sqlite3.Error, OSError) as exc:
            raise StoreError(f"store {path}: {exc}") from None

    def _migrate_from_1(self) -> None:
        """Schema 1 to 2: the decisions get their kind column, filled in for the rows recorded
        before it existed from their mode and the leading words of their reason (the only place
        a reason is read: version 1 kept nothing else), in one transaction."""
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            columns = {r[1] for r in db.execute("PRAGMA table_info(decisions)")}
            if "kind" not in columns:
                db.execute("ALTER TABLE decisions ADD COLUMN kind TEXT")
            rows = db.execute("SELECT id, mode, reason FROM decisions WHERE kind IS NULL")
            db.executemany("UPDATE decisions SET kind = ? WHERE id = ?",
                           [(_kind_of_version_1(mode, reason), i) for i, mode, reason in rows])
            db.execute("UPDATE meta SET value = ? WHERE key = 'schema'", (str(SCHEMA_VERSION),))
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        log.info("store %s: migrated from schema 1 to %d", self.path, SCHEMA_VERSION)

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
            except StoreError:
                raise
            except sqlite3.Error as exc:
                self._rollback_quietly()
                self._failed_at = time.monotonic()
                self._failure = f"store {self.path}: {exc}"
                raise StoreError(self._failure) from None
            except Exception as exc:  # a value SQLite refused: the database itself is fine
                self._rollback_quietly()
                raise self._error(exc) from None
            self._failed_at = None

    def _rollback_quietly(self) -> None:
        if self._db.in_transaction:
            try:
                self._db.execute("ROLLBACK")
            except sqlite3.Error:
                pass

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[Any]:
        with self._lock:
            try:
                return self._db.execute(sql, args).fetchall()
            except _READ_FAILURES as exc:
                raise self._error(exc) from None

    def _error(self, exc: Exception) -> StoreError:
        """A failure of a read, or a value the database refused, as one short line."""
        return StoreError(f"store {self.path}: {type(exc).__name__}: {exc}"[:300])

    # -- a cycle ---------------------------------------------------------------------------
    def record_cycle(self, room: str, row: GridRow | None, decision: DecisionRecord | None) -> None:
        """The cycle's grid row and decision, in one transaction with any cycles still pending.

        On StoreError the cycle stays pending; a pending reading or decision whose content the
        database refuses is dropped alone and counted in :attr:`rejected_cycles`.
        """
        with self._lock:
            self._pending.append((room, row, decision))
            while len(self._pending) > MAX_PENDING_CYCLES:
                self._pending.popleft()
                self.dropped_cycles += 1
            unrecordable = 0
            with self._transaction() as db:
                for pending_room, pending_row, pending_decision in self._pending:
                    # the reading and the decision each in a savepoint of its own: a part the
                    # database refuses is dropped alone
                    for part in (pending_row, pending_decision):
                        if part is None:
                            continue
                        db.execute("SAVEPOINT part")
                        try:
                            self._insert_part(db, pending_room, part)
                        except _UNRECORDABLE as exc:
                            db.execute("ROLLBACK TO part")
                            unrecordable += 1
                            log.error("store: dropped a %s of room %s at %s: %s: %s",
                                      type(part).__name__, pending_room, part.time_s,
                                      type(exc).__name__, str(exc)[:200])
                        db.execute("RELEASE part")
            self._pending.clear()
            self.rejected_cycles += unrecordable

    @property
    def pending_cycles(self) -> int:
        """Cycles waiting in memory for the database to accept them."""
        return len(self._pending)

    def _insert_part(self, db: sqlite3.Connection, room: str,
                     part: GridRow | DecisionRecord) -> None:
        if isinstance(part, GridRow):
            db.execute(
                f"INSERT OR REPLACE INTO readings VALUES (?, ?, {', '.join('?' * 5)})",
                (room, int(part.time_s), *(_nullable(v) for v in part.values())),
            )
        else:
            self._insert_decision(db, part)

    @staticmethod
    def _insert_decision(db: sqlite3.Connection, d: DecisionRecord) -> None:
        db.execute(
            "INSERT INTO decisions (room, time_s, mode, reason, duty, seq, solver, status, "
            "solve_time_ms, degraded, plan, kind) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (d.room, d.time_s, d.mode, d.reason, d.duty, d.seq, d.solver, d.status,
             d.solve_time_ms, d.degraded,
             None if d.plan is None else _plan_json(d.plan), d.kind),
        )

    def readings(self, room: str, since_s: int, until_s: int) -> list[GridRow]:
        """Grid rows with since_s <= time_s <= until_s, oldest first."""
        rows = self._query(
            "SELECT time_s, room_temperature, neighbor_temperature, ambient_temperature, "
            "solar_irradiance, heat_energy FROM readings WHERE room = ? AND time_s BETWEEN ? AND ?"
            " ORDER BY time_s", (room, int(since_s), int(until_s)))
        return [GridRow(int(r[0]), *(_nan(v) for v in r[1:])) for r in rows]

    def count_readings(self, room: str, until_s: int) -> int:
        """Grid rows of ``room`` up to ``until_s`` that hold a room temperature."""
        rows = self._query("SELECT COUNT(*) FROM readings WHERE room = ? AND time_s <= ? AND "
                           "room_temperature IS NOT NULL", (room, int(until_s)))
        return int(rows[0][0])

    def decisions(self, room: str, since_s: int, until_s: int,
                  limit: int = 10000) -> list[DecisionRecord]:
        rows = self._query(
            "SELECT room, time_s, kind, reason, duty, seq, solver, status, solve_time_ms, "
            "degraded, plan FROM decisions WHERE room = ? AND time_s BETWEEN ? AND ? "
            "ORDER BY time_s, id LIMIT ?", (room, int(since_s), int(until_s), int(limit)))
        return [_decision(r) for r in rows]

    def last_decision(self, room: str) -> DecisionRecord | None:
        rows = self._query(
            "SELECT room, time_s, kind, reason, duty, seq, solver, status, solve_time_ms, "
            "degraded, plan FROM decisions WHERE room = ? ORDER BY time_s DESC, id DESC LIMIT 1",
            (room,))
        if not rows:
            return None
        return _decision(rows[0])

    # -- sequence numbers ------------------------------------------------------------------
    def reserve_seq(self, room: str, block: int = SEQ_BLOCK, at_least: int = 0) -> tuple[int, int]:
        """A block [first, end) of sequence numbers no earlier or later call hands out, starting
        at ``at_least`` or later (numbers the controller knows were used elsewhere, e.g. the
        device's retained command). Raises StoreError where the block would reach
        :data:`service.topics.SEQ_LIMIT`."""
        with self._transaction() as db:
            first = max(self._seq_end(db, room), int(at_least))
            if first + block >= SEQ_LIMIT:
                raise StoreError(f"store {self.path}: room {room}: seq {first} + {block} would "
                                 f"reach the contract's limit 2**53")
            db.execute("INSERT OR REPLACE INTO state VALUES (?, 'seq_end', ?)",
                       (room, str(first + block)))
        return first, first + block

    def seq_end(self, room: str) -> int:
        """The end of the last block handed out (a read: it works while writes fail)."""
        with self._lock:
            try:
                return self._seq_end(self._db, room)
            except _READ_FAILURES as exc:
                raise self._error(exc) from None

    def _seq_end(self, db: sqlite3.Connection, room: str) -> int:
        """The stored block end; one that is not a number in [0, SEQ_LIMIT) (a store written by
        an older version from a forged command) is replaced by a block above the room's
        highest recorded seq, and logged."""
        row = db.execute("SELECT value FROM state WHERE room = ? AND key = 'seq_end'",
                         (room,)).fetchone()
        if row is None:
            return 0
        try:
            value = int(row[0])
        except (TypeError, ValueError):
            value = -1
        if 0 <= value < SEQ_LIMIT:
            return value
        recorded = db.execute("SELECT MAX(seq) FROM decisions WHERE room = ? AND seq >= 0",
                              (room,)).fetchone()[0]
        value = (int(recorded) + 1 if recorded is not None else 0) + SEQ_BLOCK
        log.error("store: room %s: the stored seq end %.40r is outside the contract's range; "
                  "numbering goes on from %d, above the last recorded command", room, row[0],
                  value)
        return value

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

    def audit(self, room: str | None = None, limit: int = 100) -> list[AuditEvent]:
        """The latest ``limit`` audited events (overrides, lifecycle changes), of ``room`` or
        of every room, newest first."""
        sql = "SELECT time_s, room, event, reason, until_s, actor FROM audit"
        args: list[Any] = []
        if room is not None:
            sql += " WHERE room = ?"
            args.append(room)
        rows = self._query(sql + " ORDER BY id DESC LIMIT ?", [*args, int(limit)])
        return [AuditEvent(*r) for r in rows]

    # -- the room's lifecycle (service.lifecycle) ----------------------------------------------
    def lifecycle(self, room: str) -> dict[str, Any] | None:
        """The room's stored lifecycle document, or None (none stored, or unreadable: logged)."""
        return self.state_doc(room, "lifecycle")

    def state_doc(self, room: str, key: str) -> dict[str, Any] | None:
        """The room's stored document ``key`` of the state table, or None (none stored, or
        unreadable: logged)."""
        rows = self._query("SELECT value FROM state WHERE room = ? AND key = ?", (room, key))
        if not rows:
            return None
        try:
            doc = json.loads(rows[0][0])
        except (TypeError, ValueError):
            doc = None
        if not isinstance(doc, dict):
            log.error("store: room %s: the stored %s is not a JSON object; left out", room, key)
            return None
        return doc

    def set_state_doc(self, room: str, key: str, doc: dict[str, Any], now_s: float,
                      event: str | None, reason: str = "", actor: str = "") -> None:
        """Store the room's document ``key`` (JSON, finite numbers only) in the state table and
        audit the change as ``event`` (None: not audited), in one transaction."""
        text = json.dumps(doc, sort_keys=True, allow_nan=False)
        with self._transaction() as db:
            db.execute("INSERT OR REPLACE INTO state VALUES (?, ?, ?)", (room, key, text))
            if event is not None:
                db.execute("INSERT INTO audit (time_s, room, event, reason, actor) "
                           "VALUES (?, ?, ?, ?, ?)", (now_s, room, event, reason[:500], actor))

    def set_lifecycle(self, room: str, doc: dict[str, Any], now_s: float, event: str | None,
                      reason: str = "", actor: str = "") -> None:
        """Store the room's lifecycle document and audit the change as ``event`` (None: a
        change of counters, not audited), in one transaction."""
        self.set_state_doc(room, "lifecycle", doc, now_s, event, reason, actor)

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
