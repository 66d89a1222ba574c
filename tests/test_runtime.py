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

from mpc_cases import random_network

T0 = 1_625_140_800.0


def _artifacts(tmp_path: Path, variant: str = "mpc") -> list[Path]:
    rng = np.random.default_rng(0)
    paths = []
    for minutes in (20, 180):
        path = tmp_path / f"m{minutes}-{variant}.json"
        save(path, random_network("picnn", variant, minutes, rng))
        paths.append(path)
    return paths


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
        return Decision("thermostat", 0.0, f"limit {settings.mpc.time_limit_s}")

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


def test_every_fallback_reason_of_the_decision_step_has_its_label() -> None:
    from service.metrics import fallback_kind

    assert fallback_kind("no model loaded") == "no_model"
    assert fallback_kind("warming up: 3.2 h of 8.0 h history") == "warming_up"
    assert fallback_kind("signals: room_temperature missing") == "signals"
    assert fallback_kind("override: cleaning") == "override"
    assert fallback_kind("solver: time_limit, no plan (x)") == "solver"
    assert fallback_kind("comfort watchdog: the MPC let the room leave the band by 2.1 K h in the "
                         "last 24 h with capacity unused (budget 2.0 K h)") == "comfort_watchdog"
    assert fallback_kind("something new") == "other"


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
    import json
    import sqlite3
    import threading
    import time

    from service.store import SEQ_BLOCK
    from service.topics import valve_command_payload

    class Broker:
        """The retained valve command: what the broker hands a subscriber on connection."""

        def __init__(self) -> None:
            self.retained: bytes | None = None
            self.seqs: list[int] = []

        def publish_command(self, topics: object, payload: bytes, expiry_s: int) -> bool:
            self.retained = payload
            self.seqs.append(int(json.loads(payload)["seq"]))
            return True

        def publish_status(self, topics: object, payload: bytes) -> None:
            pass

    path = tmp_path / "s.sqlite"
    settings = Settings(site="t", store=StoreSettings(path=path, busy_timeout_s=0.05),
                        rooms=[RoomSettings(name="r")])
    broker = Broker()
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
    from service.runtime import MAX_PAYLOAD_BYTES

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
