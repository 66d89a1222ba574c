"""A site's runtime: start-up refuses bad artifacts in one line, a reload checks before it swaps,
the nightly maintenance enforces retention, and several rooms share one process."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.errors import ConfigError
from models.icnn.artifact import save
from service.clock import SimClock
from service.config import RoomSettings, Settings, StoreSettings
from service.runtime import Runtime
from service.store import GridRow
from service_harness import MemoryPublisher

from mpc_cases import random_network, random_pair_files

T0 = 1_625_140_800.0


def _artifacts(tmp_path: Path, variant: str = "mpc") -> list[Path]:
    return random_pair_files(tmp_path, variant=variant)


def _settings(tmp_path: Path, models: list[Path], rooms: int = 1) -> Settings:
    return Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                    rooms=[RoomSettings(name=f"r{i}", models=models) for i in range(rooms)])


def _create(settings: Settings) -> Runtime:
    return Runtime.create(settings, SimClock(T0, 1.0, 0.0, wall_time=lambda: 0.0), connect=False)


def test_bad_artifacts_stop_start_up_in_one_line(tmp_path: Path) -> None:
    good = _artifacts(tmp_path)
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_text('{"format": "icnn-mpc-model", "version": 1, "weights": [', "utf-8")
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    cases = [
        ([corrupt, good[1]], "room r0: model"),
        ([binary, good[1]], "room r0: model"),
        ([tmp_path / "absent.json", good[1]], "room r0: model"),
        (_artifacts(tmp_path, "amos"), "not convex along rollouts; the exact MPC needs"),
        ([good[0], good[0]], "two models with a 20-minute step"),
    ]
    for models, message in cases:
        with pytest.raises(ConfigError) as info:
            _create(_settings(tmp_path, models))
        assert message in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_a_reload_checks_the_new_artifact_before_it_swaps(tmp_path: Path) -> None:
    paths = _artifacts(tmp_path)
    runtime = _create(_settings(tmp_path, paths))
    before = runtime.rooms["r0"].model
    assert before is not None and before.horizon.n_steps == 5
    paths[0].write_text("{ truncated", encoding="utf-8")
    result = runtime.reload_models()
    assert result["r0"].startswith("kept the loaded model: room r0: model")
    assert runtime.rooms["r0"].model is before and runtime.reload_error is not None
    save(paths[0], random_network("picnn", "mpc", 20, np.random.default_rng(5)))
    assert runtime.reload_models() == {"r0": "reloaded"}
    assert runtime.rooms["r0"].model is not before and runtime.reload_error is None
    runtime.store.close()


def test_maintenance_enforces_retention(tmp_path: Path) -> None:
    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite",
                                                      retention_days=1.0),
                        rooms=[RoomSettings(name="r0")])
    runtime = _create(settings)
    for k in range(1, 101):  # 100 periods, 33 h
        runtime.store.record_cycle("r0", GridRow(int(T0) - 1200 * k, 24.0), None)
    runtime.maintenance(int(T0), T0)
    kept = runtime.store.readings("r0", 0, int(T0))
    assert len(kept) == 72 and min(r.time_s for r in kept) >= T0 - 86400
    runtime.store.close()


def test_many_rooms_share_one_process_and_each_gets_its_command(tmp_path: Path) -> None:
    class Recording:
        def __init__(self) -> None:
            self.topics: list[str] = []

        def publish_command(self, topics: object, payload: bytes, expiry_s: int) -> bool:
            self.topics.append(topics.valve_command)  # type: ignore[attr-defined]
            return True

        def publish_status(self, topics: object, payload: bytes) -> None:
            pass

    runtime = _create(_settings(tmp_path, [], rooms=12))
    recording = Recording()
    for room in runtime.rooms.values():
        room.publisher = recording
    runtime.run_cycle(int(T0), T0)
    assert sorted(recording.topics) == sorted(f"icnn-mpc/t/r{i}/valve/command" for i in range(12))
    runtime.run_cycle(int(T0), T0 + 5)  # the same instant again: nothing
    assert len(recording.topics) == 12
    runtime.store.close()


def test_a_room_decided_late_in_the_site_cycle_keeps_the_readings_of_its_instant(
        tmp_path: Path) -> None:
    """Rooms decide in turn. While the first room solves, the second keeps receiving readings,
    and its inputs drop the ones older than what a row can use; at a fast simulated speed a
    slow solve is most of an hour of readings. The second room's row of the instant is still
    the readings at the instant: the site reads every row at the wake-up."""
    from models.control.decision import Decision
    from service.controller import RoomController
    from service.inputs import INSTANT_SENSORS, REQUIRED_SENSORS

    runtime = _create(_settings(tmp_path, [], rooms=2))
    first, second = runtime.rooms["r0"], runtime.rooms["r1"]
    t0 = int(T0)
    values = {"room_temperature": 21.0, "neighbor_temperature": 22.0,
              "ambient_temperature": 15.0, "solar_irradiance": 100.0}
    for name in REQUIRED_SENSORS:
        assert second.inputs.accept_sensor(name, values[name], t0 - 30, t0) is None
    plain = RoomController.run_cycle

    def slow_first(t0_s: int, now_s: float, row: GridRow | None = None,
                   solve_limit_s: float = float("inf")) -> Decision | None:
        result = plain(first, t0_s, now_s, row, solve_limit_s)
        for k in range(1, 50):  # the readings of the next 49 minutes, while "solving"
            for name in REQUIRED_SENSORS:
                ts = t0_s + 60 * k
                assert second.inputs.accept_sensor(name, values[name] + 1.0, ts, ts) is None
        return result

    first.run_cycle = slow_first  # type: ignore[method-assign]
    runtime.run_cycle(t0, T0)
    row = second._history[t0]
    assert {name: getattr(row, name) for name in INSTANT_SENSORS} == \
        {name: values[name] for name in INSTANT_SENSORS}
    assert row.solar_irradiance == 100.0
    runtime.store.close()


def test_each_room_solves_within_its_share_of_the_site_cycle_budget(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Rooms decide in turn; a slow search in one room leaves the others less of the budget,
    shared evenly, and a fast one leaves them more. The share reaches the solver as its time
    limit, below the room's own limit only."""
    import types

    import service.controller as controller_module
    import service.runtime as runtime_module
    from models.control.decision import Decision, DecisionSettings
    from service.runtime import MIN_SOLVE_SHARE_S

    clock = [0.0]
    monkeypatch.setattr(runtime_module, "time", types.SimpleNamespace(
        perf_counter=lambda: clock[0], monotonic=lambda: clock[0]))
    # each room's solve takes this long, wall s: two slow searches, then fast ones
    takes = {"r0": 3.0, "r1": 0.05, "r2": 20.0, "r3": 0.05, "r4": 0.05}
    limits: dict[str, float] = {}
    overruns: set[str] = set()

    def fake_decide(snapshot: object, model: object, settings: DecisionSettings,
                    thermostat: object, *args: object) -> Decision:
        return Decision("solver", 0.0, f"limit {settings.mpc.time_limit_s}")

    monkeypatch.setattr(controller_module, "decide", fake_decide)
    settings = _settings(tmp_path, [], rooms=5).model_copy(update={"site_cycle_budget_s": 30.0})
    runtime = _create(settings)
    for room in runtime.rooms.values():
        room.publisher = types.SimpleNamespace(
            publish_command=lambda *a: True, publish_status=lambda *a: None)
        plain = room.run_cycle

        def timed(t0_s: int, now_s: float, row: GridRow | None = None,
                  solve_limit_s: float = float("inf"), name: str = room.name,
                  plain: object = plain) -> Decision | None:
            decision = plain(t0_s, now_s, row, solve_limit_s)  # type: ignore[operator]
            limits[name] = float(decision.reason.split()[-1])
            # a search stops at its limit; a hung one (overruns) only at the hard one
            clock[0] += takes[name] if name in overruns else min(takes[name], limits[name])
            return decision  # type: ignore[no-any-return]

        room.run_cycle = timed  # type: ignore[method-assign]
    runtime.run_cycle(int(T0), T0)
    own = settings.rooms[0].solve_time_limit_s  # 10 s
    assert limits["r0"] == pytest.approx(30.0 / 5)  # 3 s used
    assert limits["r1"] == pytest.approx(27.0 / 4)  # 0.05 s used
    assert limits["r2"] == pytest.approx(26.95 / 3)  # cut at its share
    assert limits["r3"] == pytest.approx((26.95 - 26.95 / 3) / 2)
    assert limits["r4"] == own  # more left than the room's own limit
    assert clock[0] <= 30.0  # the site's cycle kept to its budget
    # a budget spent (a hung solve): every room after it still gets the least share
    clock[0] = 0.0
    takes.update(r0=40.0)
    overruns.add("r0")
    runtime.run_cycle(int(T0) + 1200, T0 + 1200)
    assert limits["r0"] == pytest.approx(6.0)
    assert [limits[f"r{i}"] for i in range(1, 5)] == [MIN_SOLVE_SHARE_S] * 4
    # one room alone: its own limit
    single = _create(_settings(tmp_path / "one", [], rooms=1))
    single.rooms["r0"].publisher = runtime.rooms["r0"].publisher
    decision = single.rooms["r0"].run_cycle(int(T0), T0, solve_limit_s=60.0)
    assert decision is not None and decision.reason == f"limit {own}"
    runtime.store.close()
    single.store.close()


def test_a_store_of_schema_1_gets_each_decision_s_kind(tmp_path: Path) -> None:
    """A store written before decisions had a kind column opens migrated: each recorded
    decision's kind from its mode and the leading words of its reason; the watchdog's hold is
    then restored from the kind alone."""
    import sqlite3

    from models.control.decision import DecisionKind
    from service.store import Store

    path = tmp_path / "v1.sqlite"
    Store(path).close()
    db = sqlite3.connect(path, isolation_level=None)
    db.execute("ALTER TABLE decisions DROP COLUMN kind")
    db.execute("UPDATE meta SET value = '1' WHERE key = 'schema'")
    reasons = {
        "mpc: optimal": "mpc", "supply off: valve closed": "supply_off",
        "no model loaded": "no_model", "warming up: 3.2 h of 8.0 h history": "warming_up",
        "signals: room_temperature missing": "signals", "override: cleaning": "override",
        "solver: time_limit, no plan (x)": "solver", "timeout: no decision within 12.0 s":
            "timeout", "comfort watchdog: the MPC let the room leave the band by 2.1 K h":
            "comfort_watchdog", "something new": "error"}
    for k, reason in enumerate(reasons):
        mode = "mpc" if reasons[reason] in ("mpc", "supply_off") else "thermostat"
        db.execute("INSERT INTO decisions (room, time_s, mode, reason, duty) "
                   "VALUES ('r', ?, ?, ?, 0.0)", (int(T0) - 1200 * (len(reasons) - k), mode,
                                                  reason))
    db.close()
    store = Store(path)
    recorded = store.decisions("r", 0, int(T0))
    assert {d.reason: d.kind for d in recorded} == reasons
    assert store._query("SELECT value FROM meta WHERE key = 'schema'") == [("2",)]
    assert all(DecisionKind(d.kind).mode == d.mode for d in recorded)
    store.close()


def test_an_mpc_command_lives_two_cycles_whatever_its_pulse_period(tmp_path: Path) -> None:
    """A 5-minute pulse period must not let the MPC's command expire before the next cycle
    renews it (validity and MQTT expiry are two 20-minute cycles); a thermostat command, renewed
    every minute, lives two of its minutes."""
    import json

    class Recording:
        def __init__(self) -> None:
            self.sent: list[tuple[dict[str, object], int]] = []

        def publish_command(self, topics: object, payload: bytes, expiry_s: int) -> bool:
            self.sent.append((json.loads(payload), expiry_s))
            return True

        def publish_status(self, topics: object, payload: bytes) -> None:
            pass

    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                        rooms=[RoomSettings(name="r", pwm_period_s=300)])
    runtime = _create(settings)
    room = runtime.rooms["r"]
    recording = Recording()
    room.publisher = recording
    room._publish(0.5, "mpc", room.settings.pwm_period_s, T0)
    room._publish(1.0, "thermostat", 60, T0 + 60)
    (mpc, mpc_expiry_s), (thermostat, thermostat_expiry_s) = recording.sent
    assert mpc["period_s"] == 300 and mpc_expiry_s == 2400
    assert mpc["valid_until"] == "2021-07-01T12:40:00Z"
    assert thermostat["period_s"] == 60 and thermostat_expiry_s == 120
    assert thermostat["valid_until"] == "2021-07-01T12:03:00Z"
    runtime.store.close()


@pytest.mark.parametrize("pwm_period_s", [0, 30, 90, 700, 1800])
def test_a_pulse_period_must_divide_the_cycle_in_whole_minutes(pwm_period_s: int) -> None:
    with pytest.raises(ValueError, match="pwm_period_s"):
        RoomSettings(name="r", pwm_period_s=pwm_period_s)


def test_the_mpc_plans_inside_the_margin_and_the_band_itself_is_shown(tmp_path: Path) -> None:
    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                        rooms=[RoomSettings(name="r", planning_margin_k=0.3)])
    runtime = _create(settings)
    room = runtime.rooms["r"]
    assert room.band.lower_c == 22.0 and room.band.upper_day_c == 25.0
    planned = room.decision_settings.comfort
    assert (planned.lower_c, planned.upper_day_c, planned.upper_night_c) == pytest.approx(
        (22.3, 24.7, 22.7))
    assert room.thermostat.band == room.band
    runtime.store.close()


def test_two_restarts_while_the_store_refuses_writes_never_repeat_a_seq(tmp_path: Path) -> None:
    """A controller whose store refuses writes counts on past its block uncommitted; the next
    one reads the old block's end from the store, below the numbers already used. The retained
    command on the broker (delivered through ``on_message`` like any message) carries the last
    seq, and numbering goes on above it: across two such restarts no seq repeats."""
    import sqlite3
    import threading
    import time

    from service.store import SEQ_BLOCK
    from service.topics import valve_command_payload


    path = tmp_path / "s.sqlite"
    settings = Settings(site="t", store=StoreSettings(path=path, busy_timeout_s=0.05),
                        rooms=[RoomSettings(name="r")])
    broker = MemoryPublisher()
    first = _create(settings)
    first.rooms["r"].publisher = broker
    first.start()
    first.rooms["r"]._publish(0.5, "mpc", 1200, T0)
    first.stop()
    # another process holds the write lock from now on: reads work, writes fail
    locker = sqlite3.connect(path, isolation_level=None)
    locker.execute("BEGIN EXCLUSIVE")
    try:
        for restart in range(2):
            runtime = _create(settings)
            room = runtime.rooms["r"]
            room.publisher = broker
            runtime.start()
            assert broker.retained is not None
            runtime.on_message("icnn-mpc/t/r/valve/command", broker.retained)
            # more commands than a block: past the block's end, nothing committed
            for k in range(SEQ_BLOCK + 10):
                room._publish(0.5, "thermostat", 60, T0 + 60 * (k + 1 + restart * 1000))
            assert room.store_error is not None and "locked" in room.store_error
            runtime.stop()
    finally:
        locker.execute("ROLLBACK")
        locker.close()
    assert len(broker.seqs) == 1 + 2 * (SEQ_BLOCK + 10)
    assert len(set(broker.seqs)) == len(broker.seqs), "a seq was used twice"
    assert broker.seqs == sorted(broker.seqs)
    # an unreadable command on the topic is counted and ignored, not a crash, and leaves the
    # numbering alone; a readable one is taken even while a cycle holds the room (the network
    # thread must never wait for a solve)
    from service.ingest import MAX_PAYLOAD_BYTES

    runtime = _create(settings)
    room = runtime.rooms["r"]
    room.publisher = broker
    runtime.on_message("icnn-mpc/t/r/valve/command", b"\xff not json")
    runtime.on_message("icnn-mpc/t/r/valve/command", b"{" * (MAX_PAYLOAD_BYTES + 1))
    runtime.on_message("icnn-mpc/t/r/valve/command", valve_command_payload(
        0.1, 1200, "mpc", 10**9, T0, T0 + 2400).replace(b'"mpc"', b'"boost"'))
    rejected = runtime.metrics.rejected
    assert {reason: rejected.labels("valve_command", reason)._value.get()
            for reason in ("not_utf8", "oversized", "bad_value")} == \
        {"not_utf8": 1, "oversized": 1, "bad_value": 1}
    assert room._seq_floor < 10**9
    high = broker.seqs[-1] + 100
    held = threading.Event()
    release = threading.Event()

    def cycle() -> None:
        with room._lock:
            held.set()
            release.wait(10)

    worker = threading.Thread(target=cycle)
    worker.start()
    held.wait(5)
    started = time.monotonic()
    runtime.on_message("icnn-mpc/t/r/valve/command", valve_command_payload(
        0.1, 1200, "mpc", high, T0, T0 + 2400))
    waited_s = time.monotonic() - started
    release.set()
    worker.join()
    assert waited_s < 1.0, waited_s
    room._publish(0.5, "mpc", 1200, T0 + 10**6)
    assert broker.seqs[-1] == high + 1
    runtime.store.close()


def test_no_valve_command_on_the_broker_stops_the_recording(tmp_path: Path) -> None:
    """A command on the room's own topic with a seq past the contract's bound (2**53) is refused
    and counted; one within the bound but far above what this controller numbers is only noted.
    Neither becomes the seq floor: the cycles after them are recorded, commands keep going out
    numbered as before, and a restart numbers on from the store, not from the forged seq."""
    import json

    from service.store import Store
    from service.topics import SEQ_LIMIT, valve_command_payload


    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                        rooms=[RoomSettings(name="r")])
    broker = MemoryPublisher()
    runtime = _create(settings)
    runtime.rooms["r"].publisher = broker
    good = json.loads(valve_command_payload(0.8, 1200, "mpc", 3, T0, T0 + 2400))
    forged = [{**good, "seq": s} for s in (10**20, 9223372036854775000, SEQ_LIMIT)]
    for payload in forged:
        runtime.on_message("icnn-mpc/t/r/valve/command", json.dumps(payload).encode())
    runtime.on_message("icnn-mpc/t/r/valve/command", valve_command_payload(
        0.8, 1200, "mpc", SEQ_LIMIT - 1, T0, T0 + 2400))
    rejected = runtime.metrics.rejected
    assert rejected.labels("valve_command", "out_of_range")._value.get() == 3
    assert rejected.labels("valve_command", "unknown_seq")._value.get() == 1
    t0 = int(T0 // 1200) * 1200
    for k in range(3):
        runtime.run_cycle(t0 + 1200 * k, t0 + 1200 * k + 1)
    assert broker.seqs == [0, 1, 2]
    assert runtime.store.decisions("r", t0 - 1, t0 + 3600)[-1].seq == 2
    ready = runtime.ready()
    assert ready.store_recording and ready.store_rejected_cycles == 0, ready
    assert runtime.metrics.store_errors.labels("record_cycle")._value.get() == 0
    runtime.stop()
    # a store that an older version floored at a forged seq numbers on above its records
    store = Store(tmp_path / "s.sqlite")
    with store._transaction() as db:
        db.execute("UPDATE state SET value = ? WHERE key = 'seq_end'", (str(10**20),))
    store.close()
    restarted = _create(settings)
    restarted.rooms["r"].publisher = broker
    restarted.run_cycle(t0 + 3600, t0 + 3601)
    assert 2 < broker.seqs[-1] < SEQ_LIMIT
    assert restarted.ready().store_recording
    restarted.stop()


def test_concurrent_overrides_leave_the_store_and_the_room_agreeing(tmp_path: Path) -> None:
    """Sets and ends of one room's override from many threads: after each round the override in
    the store is the one the running room holds (a restart brings back what was in force).
    The store's writes are slowed a little so that the threads interleave."""
    import random
    import threading
    import time

    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                        rooms=[RoomSettings(name="r")])
    runtime = _create(settings)
    room = runtime.rooms["r"]
    store = room.store
    slow_set, slow_clear = store.set_override, store.clear_override

    def set_slowly(*args: object) -> None:
        slow_set(*args)  # type: ignore[arg-type]
        time.sleep(random.random() * 0.002)

    def clear_slowly(*args: object) -> bool:
        ended = slow_clear(*args)  # type: ignore[arg-type]
        time.sleep(random.random() * 0.002)
        return ended

    store.set_override = set_slowly  # type: ignore[method-assign]
    store.clear_override = clear_slowly  # type: ignore[method-assign]
    mismatches = 0
    for round_ in range(30):
        def act(k: int, round_: int = round_) -> None:
            if k % 2:
                room.set_override(f"r{round_}-{k}", None, "127.0.0.1", T0 + round_)
            else:
                room.clear_override("127.0.0.1", T0 + round_)

        threads = [threading.Thread(target=act, args=(k,)) for k in range(10)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        stored = store.overrides().get("r")
        held = room.override
        if (stored is None) != (held is None) or (stored and held and
                                                   stored.reason != held.reason):
            mismatches += 1
    assert mismatches == 0
    runtime.stop()


@pytest.mark.parametrize("retained_mode", ["mpc", "thermostat"])
def test_a_restart_keeps_a_valid_mpc_command_in_force(tmp_path: Path, retained_mode: str) -> None:
    """A controller restarted while its last MPC command (duty 0.80) is valid and retained on
    the broker sends no thermostat command over it until the readings, were they coming, would
    have arrived; then (none came) the thermostat decides. Where the broker holds a thermostat
    command instead, the thermostat goes on at once."""

    from service.store import DecisionRecord, Store
    from service.topics import valve_command_payload


    t0 = int(T0) - 1200
    path = tmp_path / "s.sqlite"
    store = Store(path)
    store.record_cycle("r", GridRow(t0, 23.5), DecisionRecord("r", t0, "mpc", "mpc: optimal",
                                                              0.8, 5))
    store.close()
    settings = Settings(site="t", store=StoreSettings(path=path), rooms=[RoomSettings(name="r")])
    runtime = _create(settings)
    room = runtime.rooms["r"]
    broker = MemoryPublisher()
    room.publisher = broker
    room.restore(T0)  # what Runtime.start does first
    runtime.on_message("icnn-mpc/t/r/valve/command", valve_command_payload(
        0.8 if retained_mode == "mpc" else 0.0, 1200 if retained_mode == "mpc" else 60,
        retained_mode, 5, t0, t0 + 2400))
    room.run_minute(int(T0) + 60, T0 + 60)
    if retained_mode == "mpc":
        assert broker.commands == [] and room.mode == "mpc"
        assert room.reason.startswith("restarted: the MPC command of")
        command = room.status(T0 + 60, None).last_command
        assert command is not None and command.duty == 0.8
        room.run_minute(int(T0) + 180, T0 + 180)  # past the readings' maximum age (120 s)
        assert room.reason.startswith("signals:")
    assert [c["mode"] for c in broker.commands] == ["thermostat"]
    assert room.mode == "thermostat"
    runtime.stop()


def test_a_july_start_is_not_locked_into_heating(tmp_path: Path) -> None:
    """Without a supply mode from the gateway: a controller started at 04:00 UTC on 24 July
    with a 12 C morning cools (the calendar decides until the running mean has run a day);
    a day of 8 C readings then gives heating; and a restart with that day recorded heats at
    once, its mean fed from the store."""
    from models.timebase import parse_utc

    start = parse_utc("2026-07-24T04:00:00Z")
    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                        rooms=[RoomSettings(name="r")])
    runtime = _create(settings)
    room = runtime.rooms["r"]
    room.restore(start)
    assert room.inputs.accept_sensor("ambient_temperature", 12.0, start, start) is None
    room.run_minute(start, start)
    assert room.supply_mode(start) == "cooling"
    t = start
    for k in range(1, 26 * 3):  # 26 h of cycles at 8 C
        t = start + 1200 * k
        for name, value in (("ambient_temperature", 8.0), ("room_temperature", 23.0),
                            ("neighbor_temperature", 23.0), ("solar_irradiance", 0.0)):
            assert room.inputs.accept_sensor(name, value, t - 10, t) is None
        room.run_cycle(t, t + 1)
        if t - start < 23 * 3600:
            assert room.supply_mode(t + 1) == "cooling", (t - start) / 3600
    assert room.supply_mode(t + 1) == "heating"
    runtime.stop()
    restarted = _create(settings)
    restarted.rooms["r"].restore(t + 60)
    assert restarted.rooms["r"].supply_mode(t + 60) == "heating"
    restarted.stop()


def test_a_cycle_waits_briefly_for_the_readings_due_at_its_instant(tmp_path: Path) -> None:
    """A gateway reading every minute: the :00 readings that arrive 50 ms after the wake-up
    make the cycle's row; a cycle that runs late does not wait, and a sensor silent for two
    intervals is not waited for."""
    import threading
    import time

    runtime = _create(Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                               rooms=[RoomSettings(name="r0", commissioning={"enabled": False})]))
    inputs = runtime.rooms["r0"].inputs
    t0 = int(T0) + 1200
    sensors = ("room_temperature", "neighbor_temperature", "ambient_temperature")
    for k in range(4, 0, -1):
        for name in sensors:
            assert inputs.accept_sensor(name, 20.0, t0 - 60 * k, t0 - 60 * k) is None
    assert inputs.due(t0) == list(sensors)

    def late() -> None:
        for name in sensors:
            inputs.accept_sensor(name, 23.0, t0, t0 + 2)

    timer = threading.Timer(0.05, late)
    timer.start()
    runtime.run_cycle(t0, t0 + 1.0)
    timer.join()
    row = runtime.store.readings("r0", t0, t0)[0]
    assert row.room_temperature == 23.0 and row.ambient_temperature == 23.0
    # late by more than the grace: no wait, the reading of a minute before makes the row
    t1 = t0 + 1200
    for name in sensors:
        assert inputs.accept_sensor(name, 21.0, t1 - 60, t1 - 60) is None
    started = time.monotonic()
    assert runtime.await_due_readings(t1, t1 + 241.0) == {"r0": list(sensors)}
    assert time.monotonic() - started < 0.5  # the 1 s a cycle on time could wait: not waited
    # silent for two intervals: not due
    assert inputs.due(t1 + 120) == []
    runtime.store.close()
