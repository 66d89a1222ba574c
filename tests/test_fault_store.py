"""The store fails under a running ``serve``: another process holds the database's write lock,
then the disk is full (SQLite's ``max_page_count``). Every cycle still publishes its command, the
error shows in /status and /metrics, nothing committed before is lost, and the cycles of the lock
are written once it is released."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

import paho.mqtt.client as mqtt
import paho.mqtt.publish as publish
import pytest

from conftest import Broker
from live_site import LiveSite, live_site
from models.timebase import parse_utc
from service.store import Store
from service.topics import valve_command_payload
from service_harness import Serve, wait_for

pytestmark = pytest.mark.slow  # a real serve or many generated files: 10-60 s

SPEED = 600.0
PERIOD_S = 1200
PERIOD_WALL_S = PERIOD_S / SPEED
BASE = "icnn-mpc/storefault/r"


def _serve(site: LiveSite, log: str, **store: object) -> Serve:
    # half a second of waiting for a lock keeps a cycle well inside a 2 s period
    config = site.config(log, sections={"store": {"busy_timeout_s": 0.5, **store}})
    serve = site.serve(config, log)
    serve.wait_healthy()
    return serve


def _decisions(path: Path) -> list[int]:
    store = Store(path)
    times = [d.time_s for d in store.decisions("r", 0, 2**40)]
    store.close()
    return times


@pytest.fixture
def site(mosquitto_broker: Broker, model_pair: list[Path], tmp_path: Path) -> Iterator[LiveSite]:
    with live_site(mosquitto_broker, tmp_path, name="storefault", start="2021-07-05T10:00:00Z",
                   speed=SPEED, models=model_pair, bases={"r": BASE}) as s:
        yield s


def test_a_locked_then_full_store_never_stops_a_command(site: LiveSite) -> None:
    serve = _serve(site, "serve-1")
    try:
        wait_for(lambda: len(_decisions(site.store)) >= 2, 6 * PERIOD_WALL_S + 10,
                 "two recorded cycles")
        before = _decisions(site.store)
        # another process takes the write lock and keeps it for three periods
        locker = sqlite3.connect(site.store, isolation_level=None)
        locker.execute("BEGIN EXCLUSIVE")
        locked_at = site.clock.now_s()
        wait_for(lambda: len(site.mpc_commands_after(locked_at)) >= 3, 4 * PERIOD_WALL_S + 5,
                 "three MPC commands while the store is locked")
        status = serve.status("r")
        metrics = serve.metrics()
        ready = serve.http.get("/ready")
        locker.execute("ROLLBACK")
        locker.close()
        assert "database is locked" in str(status["store_error"]), status["store_error"]
        assert "kept to write later" in str(status["store_error"])
        assert metrics['icnn_mpc_store_errors_total{operation="record_cycle"}'] >= 1
        assert metrics["icnn_mpc_store_pending_cycles"] >= 1
        assert ready.status_code == 503 and ready.json()["store_writable"] is False
        # released: the next cycle writes the ones kept meanwhile, the error clears
        wait_for(lambda: serve.status("r")["store_error"] is None, 2 * PERIOD_WALL_S + 8,
                 "the store error to clear")
        assert serve.metrics()["icnn_mpc_store_pending_cycles"] == 0
    finally:
        assert serve.stop() == 0, serve.output()[-2000:]
    after_lock = _decisions(site.store)
    assert after_lock[: len(before)] == before
    assert after_lock == list(range(after_lock[0], after_lock[-1] + 1, PERIOD_S)), after_lock
    locked_cycles = [t for t in after_lock if t > locked_at]
    assert len(locked_cycles) >= 3

    # a full disk: the file may not grow beyond its present size
    db = sqlite3.connect(site.store)
    pages = int(db.execute("PRAGMA page_count").fetchone()[0])
    db.close()
    # the device last accepted a seq far beyond the store's blocks (as from a controller that
    # counted on uncommitted while its store refused writes): the retained command on the
    # broker tells the next controller to go on above it
    floor = max(int(c["seq"]) for c in site.recorder.commands()) + 5000  # type: ignore[call-overload]
    now = site.clock.now_s()
    publish.single(f"{BASE}/valve/command", valve_command_payload(0.0, 60, "thermostat", floor,
                   now, now + 120), qos=1, retain=True, hostname=site.broker.host,
                   port=site.broker.port, protocol=mqtt.MQTTv5)  # fmt: skip
    restarted_at = site.clock.now_s()
    serve = _serve(site, "serve-2", max_page_count=pages)
    try:
        wait_for(lambda: "database or disk is full" in str(serve.status("r")["store_error"]),
                 20 * PERIOD_WALL_S, "the disk to be full")
        full_at = site.clock.now_s()
        wait_for(lambda: len(site.mpc_commands_after(full_at)) >= 2, 3 * PERIOD_WALL_S + 5,
                 "MPC commands with a full disk")
        metrics = serve.metrics()
        assert metrics['icnn_mpc_store_errors_total{operation="record_cycle"}'] >= 1
    finally:
        assert serve.stop() == 0, serve.output()[-2000:]
    db = sqlite3.connect(site.store)
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    db.close()
    final = _decisions(site.store)
    assert final[: len(after_lock)] == after_lock  # nothing committed before is lost
    seqs = [int(c["seq"]) for c in site.recorder.commands()]  # type: ignore[call-overload]
    assert len(set(seqs)) == len(seqs)  # not even across the restart with a full disk
    after = [int(c["seq"]) for c in site.recorder.commands()  # type: ignore[call-overload]
             if parse_utc(str(c["ts"])) >= restarted_at and int(c["seq"]) != floor]
    assert after and min(after) > floor, (floor, after[:5])
    assert "Traceback" not in serve.output()
