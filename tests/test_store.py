"""The SQLite store: what a cycle commits survives a kill -9, seq never repeats, a full disk is a
StoreError (not a crash), retention prunes."""

from __future__ import annotations

import json
import math
import sqlite3
import subprocess
import sys
import textwrap
import time
from dataclasses import asdict, replace
from pathlib import Path

import pytest

from models.control.decision import Plan
from service.store import DecisionRecord, GridRow, Override, Store, StoreError

REPO = Path(__file__).resolve().parents[1]
PLAN = Plan(start_s=2400, step_end_s=(3600, 6000), u_kwh=(-0.1, -0.0),
            room_temperature_c=(24.5, 24.25), lower_c=(21.0, 21.0), upper_c=(25.0, 25.0),
            solver="clarabel", status="optimal", cost=1.5, solve_time_s=0.0125,
            supply_mode="cooling")


def _cycle(store: Store, room: str, t: int, plan: Plan = PLAN) -> None:
    store.record_cycle(room, GridRow(t, 24.0, 23.0, 20.0, 100.0, -0.01),
                       DecisionRecord(room, t, "mpc", "mpc: optimal", 0.4, t // 1200, "clarabel",
                                      "optimal", 12.5, None, plan))


def test_a_cycle_round_trips_with_missing_values(tmp_path: Path) -> None:
    store = Store(tmp_path / "s.sqlite")
    store.record_cycle("a", GridRow(1200, room_temperature=24.0), None)
    _cycle(store, "a", 2400)
    rows = store.readings("a", 0, 10**10)
    assert [r.time_s for r in rows] == [1200, 2400]
    assert rows[0].room_temperature == 24.0 and math.isnan(rows[0].solar_irradiance)
    last = store.last_decision("a")
    assert last is not None and last.plan == PLAN and last.duty == 0.4
    assert store.readings("b", 0, 10**10) == []


def test_a_plan_is_kept_as_the_json_of_its_fields(tmp_path: Path) -> None:
    """The plan column holds a JSON object of the plan's fields, sequences as arrays; a plan
    recorded before its supply mode was reads with the mode's default."""
    path = tmp_path / "s.sqlite"
    store = Store(path)
    _cycle(store, "a", 2400)
    legacy = {k: v for k, v in json.loads(json.dumps(asdict(PLAN))).items()
              if k != "supply_mode"}
    db = sqlite3.connect(path)
    stored = db.execute("SELECT plan FROM decisions").fetchone()[0]
    with db:
        db.execute("UPDATE decisions SET plan = ?", (json.dumps(legacy),))
    db.close()
    assert stored == json.dumps(asdict(PLAN))
    assert json.loads(stored)["u_kwh"] == [-0.1, -0.0]
    last = store.last_decision("a")
    assert last is not None and last.plan == replace(PLAN, supply_mode="")


@pytest.mark.parametrize(("stored", "plan"), [
    # a field a later version records is left out
    (json.dumps({**asdict(PLAN), "kalman_gain": 0.5, "horizon_name": "paper"}), PLAN),
    # a plan that is not one: the decision stands without it
    ("{not json", None),
    (json.dumps({**asdict(PLAN), "u_kwh": None}), None),
    (json.dumps({**asdict(PLAN), "start_s": [1]}), None),
    (json.dumps({**asdict(PLAN), "room_temperature_c": ["warm"]}), None),
    (json.dumps([1, 2]), None),
])
def test_a_stored_plan_of_another_version_or_unreadable_never_fails_a_read(
        tmp_path: Path, stored: str, plan: Plan | None,
        caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "s.sqlite"
    store = Store(path)
    _cycle(store, "a", 2400)
    db = sqlite3.connect(path)
    with db:
        db.execute("UPDATE decisions SET plan = ?", (stored,))
    db.close()
    last = store.last_decision("a")
    assert last is not None and last.duty == 0.4 and last.kind == "mpc"
    assert [d.time_s for d in store.decisions("a", 0, 10**10)] == [2400]
    if plan is not None:
        assert last.plan == plan
    else:
        assert last.plan is None and "plan of room a at 2400 is unreadable" in caplog.text


def test_committed_cycles_survive_kill_9(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    code = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(REPO)!r})
        from service.store import Store, GridRow, DecisionRecord
        s = Store({str(path)!r})
        for k in range(1, 51):
            s.record_cycle("a", GridRow(k * 1200, 24.0), DecisionRecord("a", k * 1200, "mpc",
                           "r", 0.5, k))
        s.reserve_seq("a")
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert result.returncode == -9
    store = Store(path)
    assert len(store.readings("a", 0, 10**10)) == 50
    assert len(store.decisions("a", 0, 10**10)) == 50


def test_sequence_numbers_never_repeat_across_reopen(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    first = Store(path).reserve_seq("a", block=10)
    second = Store(path).reserve_seq("a", block=10)
    other = Store(path).reserve_seq("b", block=10)
    assert first == (0, 10) and second == (10, 20) and other == (0, 10)
    # numbers known to be used elsewhere (the broker's retained command) raise the next block
    assert Store(path).reserve_seq("a", block=10, at_least=500) == (500, 510)
    assert Store(path).reserve_seq("a", block=10, at_least=3) == (510, 520)


def test_overrides_and_their_audit_survive(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    store = Store(path)
    store.set_override(Override("a", 100.0, 5000.0, "cleaning", "10.0.0.7"), 100.0)
    again = Store(path)
    assert again.overrides()["a"] == Override("a", 100.0, 5000.0, "cleaning", "10.0.0.7")
    assert again.clear_override("a", 200.0, "override ended", "10.0.0.8")
    assert not again.clear_override("a", 201.0, "override ended", "x")
    events = [(e.event, e.actor) for e in again.audit("a")]
    assert events == [("override ended", "10.0.0.8"), ("override set", "10.0.0.7")]


def test_a_full_disk_is_a_store_error_and_loses_nothing_committed(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    Store(path).close()
    store = Store(path, max_page_count=12)
    written = 0
    with pytest.raises(StoreError, match="database or disk is full"):
        for k in range(1, 10000):
            _cycle(store, "a", k * 1200)
            written = k
    assert written > 0
    assert len(Store(path).readings("a", 0, 10**10)) == written


def test_retention_prunes_old_rows(tmp_path: Path) -> None:
    store = Store(tmp_path / "s.sqlite")
    for k in range(1, 11):
        _cycle(store, "a", k * 1200)
    assert store.prune(6 * 1200) == 10
    assert [r.time_s for r in store.readings("a", 0, 10**10)] == [6 * 1200 + 1200 * i
                                                                  for i in range(5)]


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    store = Store(path)
    store._db.execute("UPDATE meta SET value = '99' WHERE key = 'schema'")
    store.close()
    with pytest.raises(StoreError, match="schema version 99"):
        Store(path)


def test_a_locked_store_fails_fast_keeps_the_cycles_and_writes_them_later(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    store = Store(path, busy_timeout_s=0.2, retry_after_s=0.5)
    _cycle(store, "a", 1200)
    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    started = time.monotonic()
    with pytest.raises(StoreError, match="database is locked"):
        _cycle(store, "a", 2400)
    waited = time.monotonic() - started
    for k in (3, 4, 5):  # a hundred rooms would not wait 0.2 s each
        started = time.monotonic()
        with pytest.raises(StoreError, match="next try in"):
            _cycle(store, "b", k * 1200)
        assert time.monotonic() - started < 0.05 < waited
    assert store.pending_cycles == 4 and not store.writable()
    assert len(Store(path).decisions("a", 0, 10**10)) == 1  # readers are not blocked
    other.execute("ROLLBACK")
    other.close()
    time.sleep(0.5)
    _cycle(store, "a", 6 * 1200)
    assert store.pending_cycles == 0
    assert [d.time_s for d in store.decisions("a", 0, 10**10)] == [1200, 2400, 7200]
    assert [d.time_s for d in store.decisions("b", 0, 10**10)] == [3600, 4800, 6000]


def test_reads_of_the_sequence_work_while_writes_fail(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    store = Store(path, busy_timeout_s=0.1)
    assert store.reserve_seq("a") == (0, 256)
    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    with pytest.raises(StoreError):
        store.reserve_seq("a")
    assert store.seq_end("a") == 256 and store.seq_end("b") == 0
    other.close()


def test_a_cycle_the_database_cannot_take_never_blocks_the_ones_after_it(tmp_path: Path) -> None:
    """A pending decision whose content SQLite refuses (an integer past 64 bits, a plan that is
    not JSON) is dropped and counted; its reading and the cycles around it are recorded, and
    every failure inside a transaction comes out as StoreError."""
    store = Store(tmp_path / "s.sqlite")
    poisoned = [DecisionRecord("a", 1200, "mpc", "mpc: optimal", 0.5, 10**20),
                DecisionRecord("a", 2400, "mpc", "mpc: optimal", 0.5, 7,
                               plan=replace(PLAN, cost=math.nan))]
    store.record_cycle("a", GridRow(0, 22.0), DecisionRecord("a", 0, "mpc", "ok", 0.1, 1))
    for record in poisoned:
        store.record_cycle("a", GridRow(record.time_s, 22.0), record)
    store.record_cycle("a", GridRow(3600, 22.0), DecisionRecord("a", 3600, "mpc", "ok", 0.2, 8))
    assert [d.seq for d in store.decisions("a", -1, 4000)] == [1, 8]
    assert [r.time_s for r in store.readings("a", -1, 4000)] == [0, 1200, 2400, 3600]
    assert store.rejected_cycles == 2 and store.pending_cycles == 0
    with pytest.raises(StoreError, match="OverflowError"):
        store.readings("a", 10**20, 10**21)
    with pytest.raises(StoreError, match="limit"):
        store.reserve_seq("a", at_least=2**53)
    assert store.writable()
