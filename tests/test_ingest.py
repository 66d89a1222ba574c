"""One path from an MQTT message to a room's inputs: every kind accepted, every rejection reason
with its kind and log line, topics of no room ignored, oversized payloads refused unread; and
the live runtime and the backtest both take that path."""

from __future__ import annotations

import json
import logging
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from models.signals import SENSOR_NAMES
from models.timebase import format_utc, parse_utc
from models.weather.forecast import WeatherForecast
from service.backtest import loop
from service.backtest.loop import BacktestSpec, run_backtest
from service.clock import SimClock
from service.config import RoomSettings, Settings, StoreSettings
from service.ingest import (
    MAX_PAYLOAD_BYTES,
    NOT_OURS,
    REJECTION_REASONS,
    Accepted,
    Ingested,
    Rejected,
    ingest,
)
from service.runtime import Runtime
from service.simroom.device import WeatherSource
from service.topics import (
    SEQ_LIMIT,
    PayloadError,
    Topics,
    forecast_payload,
    sensor_payload,
    supply_mode_payload,
    valve_command_payload,
)

T0 = 1_782_907_200.0  # 2026-07-01T12:00:00Z, on the grid
TS = format_utc(T0)
TOPICS = Topics("icnn-mpc/t/r")
GOOD_SENSOR = sensor_payload(24.0, T0)
GOOD_SUPPLY = supply_mode_payload("cooling", T0)
GOOD_FORECAST = forecast_payload([T0 + 1200 * k for k in range(1, 4)], [20.0, 21.0, 22.0],
                                 [0.0, 10.0, 20.0])
GOOD_COMMAND = valve_command_payload(0.5, 1200, "mpc", 3, T0, T0 + 2400)
OVERSIZED = b" " * (MAX_PAYLOAD_BYTES + 1)


def _runtime(tmp_path: Path) -> Runtime:
    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                        rooms=[RoomSettings(name="r")])
    return Runtime.create(settings, SimClock(T0, 1.0, 0.0, wall_time=lambda: 0.0), connect=False)


def _forecast(times_s: list[float]) -> bytes:
    n = len(times_s)
    return forecast_payload(times_s, [20.0] * n, [0.0] * n)


def _sensor(data: Any) -> bytes:
    return json.dumps(data).encode()


def _command(**change: Any) -> bytes:
    return json.dumps({**json.loads(GOOD_COMMAND), **change}).encode()


#: (topic, payload sent first, payload, kind, reason)
REJECTIONS: list[tuple[str, bytes | None, bytes, str, str]] = [
    (TOPICS.sensor("room_temperature"), None, b"", "sensor", "empty"),
    (TOPICS.sensor("room_temperature"), None, b"\xff\xfe", "sensor", "not_utf8"),
    (TOPICS.sensor("room_temperature"), None, b"{", "sensor", "not_json"),
    (TOPICS.sensor("room_temperature"), None, b'"24.0"', "sensor", "wrong_type"),
    (TOPICS.sensor("room_temperature"), None, _sensor({"value": 24.0}), "sensor",
     "missing_field"),
    (TOPICS.sensor("room_temperature"), None, _sensor({"value": 24.0, "ts": TS, "unit": "C"}),
     "sensor", "unknown_field"),
    (TOPICS.sensor("room_temperature"), None, b"NaN", "sensor", "not_finite"),
    (TOPICS.sensor("room_temperature"), None, b"296.5", "sensor", "out_of_range"),
    (TOPICS.sensor("room_temperature"), None, _sensor({"value": 24.0, "ts": "banana"}),
     "sensor", "bad_timestamp"),
    (f"{TOPICS.base}/sensor/humidity", None, b"50", "sensor", "unknown_sensor"),
    (TOPICS.sensor("room_temperature"), None, sensor_payload(24.0, T0 - 86400), "sensor",
     "stale"),
    (TOPICS.sensor("room_temperature"), None, sensor_payload(24.0, T0 + 3600), "sensor",
     "future"),
    (TOPICS.sensor("room_temperature"), GOOD_SENSOR, GOOD_SENSOR, "sensor", "duplicate"),
    (TOPICS.sensor("room_temperature"), GOOD_SENSOR, sensor_payload(24.0, T0 - 60), "sensor",
     "out_of_order"),
    (TOPICS.sensor("heat_energy"), None, OVERSIZED, "sensor", "oversized"),
    (TOPICS.supply_mode, None, b'"COOLING"', "supply_mode", "bad_value"),
    (TOPICS.supply_mode, None, supply_mode_payload("cooling", T0 + 3600), "supply_mode",
     "future"),
    (TOPICS.supply_mode, GOOD_SUPPLY, GOOD_SUPPLY, "supply_mode", "duplicate"),
    (TOPICS.supply_mode, GOOD_SUPPLY, supply_mode_payload("off", T0 - 60), "supply_mode",
     "out_of_order"),
    (TOPICS.supply_mode, None, OVERSIZED, "supply_mode", "oversized"),
    (TOPICS.forecast_weather, None, b"[]", "forecast", "wrong_type"),
    (TOPICS.forecast_weather, None, _sensor({"ts": [], "ambient_temperature": [],
                                             "solar_irradiance": []}), "forecast",
     "wrong_length"),
    (TOPICS.forecast_weather, None, _sensor({"ts": [TS], "ambient_temperature": [20.0, 21.0],
                                             "solar_irradiance": [0.0]}), "forecast",
     "length_mismatch"),
    (TOPICS.forecast_weather, None, _sensor({"ts": [TS, TS], "ambient_temperature": [20.0, 21.0],
                                             "solar_irradiance": [0.0, 0.0]}), "forecast",
     "not_increasing"),
    (TOPICS.forecast_weather, None, _forecast([T0 - 2400, T0 - 1200]), "forecast", "stale"),
    (TOPICS.forecast_weather, None, _forecast([T0 + 86400]), "forecast", "future"),
    (TOPICS.forecast_weather, None, _forecast([T0 + 1200, T0 + 2400, T0 + 4800]), "forecast",
     "irregular"),
    (TOPICS.forecast_weather, None, OVERSIZED, "forecast", "oversized"),
    (TOPICS.valve_command, None, _command(seq=SEQ_LIMIT), "valve_command", "out_of_range"),
    (TOPICS.valve_command, None, _command(valid_until=TS), "valve_command", "bad_timestamp"),
    (TOPICS.valve_command, None, _command(mode="boost"), "valve_command", "bad_value"),
    (TOPICS.valve_command, None, _command(seq=SEQ_LIMIT - 1), "valve_command", "unknown_seq"),
    (TOPICS.valve_command, None, OVERSIZED, "valve_command", "oversized"),
]


@pytest.mark.parametrize(("topic", "before", "payload", "kind", "reason"), REJECTIONS,
                         ids=[f"{kind}-{reason}" for _, _, _, kind, reason in REJECTIONS])
def test_every_rejection_has_its_kind_and_reason(tmp_path: Path, topic: str,
                                                 before: bytes | None, payload: bytes,
                                                 kind: str, reason: str) -> None:
    runtime = _runtime(tmp_path)
    rooms = runtime._by_base
    if before is not None:
        assert ingest(topic, before, T0, rooms) == Accepted(kind)  # type: ignore[arg-type]
    result = ingest(topic, payload, T0, rooms)
    assert isinstance(result, Rejected), result
    assert (result.kind, result.reason, result.error) == (kind, reason, None)
    assert result.message.startswith(topic) or result.message.startswith(topic.split("/", 3)[3])
    assert len(result.message) < 1000
    runtime.store.close()


def test_the_rejections_above_reach_every_reason(tmp_path: Path) -> None:
    """Every reason but the parsers' catch-all ``invalid`` (a schema problem of no kind of its
    own), which passes through as any parser's reason does; a reason outside the bounded set
    never comes out."""
    reached = {reason for *_, reason in REJECTIONS} | {"internal_error"}
    assert reached == set(REJECTION_REASONS) - {"invalid"}
    assert len(REJECTION_REASONS) == len(set(REJECTION_REASONS))


def test_the_log_line_of_each_rejection_names_the_topic_and_what_happened(
        tmp_path: Path) -> None:
    runtime = _runtime(tmp_path)
    rooms = runtime._by_base
    topic = TOPICS.sensor("room_temperature")
    assert ingest(topic, OVERSIZED, T0, rooms) == Rejected(
        "sensor", "oversized", f"{topic}: {MAX_PAYLOAD_BYTES + 1} bytes")
    assert ingest(topic, sensor_payload(24.0, T0 - 86400), T0, rooms) == Rejected(
        "sensor", "stale", f"{topic}: rejected (stale)")
    assert ingest(TOPICS.valve_command, _command(seq=SEQ_LIMIT - 1), T0, rooms) == Rejected(
        "valve_command", "unknown_seq",
        f"{TOPICS.valve_command}: not taken as the seq floor (unknown_seq)")
    result = ingest(topic, b"296.5", T0, rooms)
    assert isinstance(result, Rejected)
    assert result.message == "sensor/room_temperature: value: 296.5 outside [-40.0, 80.0]"
    runtime.store.close()


def test_a_fault_of_ours_is_an_internal_error_and_a_reason_outside_the_set_is_invalid(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    runtime = _runtime(tmp_path)
    rooms = runtime._by_base

    def broken(*args: object) -> None:
        raise ValueError("boom")

    monkeypatch.setattr(runtime.rooms["r"].inputs, "accept_forecast", broken)
    result = ingest(TOPICS.forecast_weather, GOOD_FORECAST, T0, rooms)
    assert isinstance(result, Rejected) and isinstance(result.error, ValueError)
    assert (result.kind, result.reason, result.message) == (
        "forecast", "internal_error", f"{TOPICS.forecast_weather}: ValueError: boom")

    def unnamed(*args: object) -> None:
        raise PayloadError("sensor/supply_mode: something new", "no_such_reason")

    monkeypatch.setattr("service.ingest.parse_supply_mode", unnamed)
    assert ingest(TOPICS.supply_mode, GOOD_SUPPLY, T0, rooms) == Rejected(
        "supply_mode", "invalid", "sensor/supply_mode: something new")
    runtime.store.close()


def test_every_kind_is_accepted_and_kept(tmp_path: Path) -> None:
    runtime = _runtime(tmp_path)
    room = runtime.rooms["r"]
    rooms = runtime._by_base
    for k, name in enumerate(SENSOR_NAMES):
        assert ingest(TOPICS.sensor(name), sensor_payload(1.0 + k, T0 - 10), T0, rooms) == \
            Accepted("sensor")
        assert room.inputs.latest(name).value == 1.0 + k  # type: ignore[union-attr]
    # a bare number is stamped on arrival
    assert ingest(TOPICS.sensor("room_temperature"), b"23.5", T0 + 5, rooms) == \
        Accepted("sensor")
    assert room.inputs.latest("room_temperature").ts_s == T0 + 5  # type: ignore[union-attr]
    assert ingest(TOPICS.supply_mode, GOOD_SUPPLY, T0, rooms) == Accepted("supply_mode")
    assert room.inputs.supply_mode() == "cooling"
    assert ingest(TOPICS.forecast_weather, GOOD_FORECAST, T0, rooms) == Accepted("forecast")
    assert isinstance(room.inputs.forecast(T0), WeatherForecast)
    assert not room.command_seen.is_set()
    assert ingest(TOPICS.valve_command, GOOD_COMMAND, T0, rooms) == Accepted("valve_command")
    assert room.command_seen.is_set()
    runtime.store.close()


@pytest.mark.parametrize("topic", [
    "icnn-mpc/t/other/sensor/room_temperature",  # another room's base
    "icnn-mpc/t/sensor/room_temperature",
    "icnn-mpc/t/r/valve/command/x",
    TOPICS.controller_status,  # the room's own, but no input
    "icnn-mpc/t/controller/availability",
    "icnn-mpc/t/r/forecast/other",
    "",
])
def test_a_topic_of_no_room_is_not_ours_even_when_oversized(tmp_path: Path, topic: str) -> None:
    runtime = _runtime(tmp_path)
    assert ingest(topic, b"1", T0, runtime._by_base) is NOT_OURS
    assert ingest(topic, OVERSIZED, T0, runtime._by_base) is NOT_OURS
    runtime.store.close()


def _counted(runtime: Runtime) -> Counter[tuple[str, ...]]:
    out: Counter[tuple[str, ...]] = Counter()
    for counter, name in ((runtime.metrics.accepted, "accepted"),
                          (runtime.metrics.rejected, "rejected")):
        for family in counter.collect():
            for sample in family.samples:
                if sample.name.endswith("_total") and sample.value:
                    out[(name, *sample.labels.values())] += int(sample.value)
    return out


def test_the_runtime_counts_and_logs_what_ingest_says(tmp_path: Path,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    """The same messages to a runtime's ``on_message`` and straight to ``ingest`` on a twin:
    each rejection counted under its kind and reason and logged with its message, each accepted
    input counted under its kind, a taken valve command and a topic of no room not counted."""
    messages = [(TOPICS.sensor("room_temperature"), GOOD_SENSOR),
                (TOPICS.supply_mode, GOOD_SUPPLY),
                (TOPICS.forecast_weather, GOOD_FORECAST),
                (TOPICS.valve_command, GOOD_COMMAND),
                ("icnn-mpc/t/other/sensor/room_temperature", GOOD_SENSOR)]
    messages += [(topic, payload) for topic, _, payload, *_ in REJECTIONS]
    live = _runtime(tmp_path / "live")
    twin = _runtime(tmp_path / "twin")
    results: list[Ingested] = []
    with caplog.at_level(logging.WARNING, logger="service.runtime"):
        for topic, payload in messages:
            live.on_message(topic, payload)
            results.append(ingest(topic, payload, T0, twin._by_base))
    expected: Counter[tuple[str, ...]] = Counter()
    for result in results:
        if isinstance(result, Rejected):
            expected[("rejected", result.kind, result.reason)] += 1
        elif isinstance(result, Accepted) and result.kind != "valve_command":
            expected[("accepted", result.kind)] += 1
    assert _counted(live) == expected
    assert expected[("accepted", "sensor")] == 1 and expected[("rejected", "sensor", "duplicate")]
    logged = {r.getMessage() for r in caplog.records}
    for result in results:
        if isinstance(result, Rejected):
            assert f"rejected payload: {result.message}"[:300] in logged, result
    live.store.close()
    twin.store.close()


def test_the_backtest_hands_its_readings_to_ingest(monkeypatch: pytest.MonkeyPatch) -> None:
    """A backtest of 20 minutes: every sensor reading, supply mode and forecast goes through
    ``ingest`` on the room's topics, and what it rejects is the backtest's rejected count."""
    seen: list[tuple[str, Ingested]] = []

    def spy(topic: str, payload: bytes, received_s: float, rooms: Any) -> Ingested:
        if topic.endswith("/sensor/heat_energy"):
            payload = b""  # refused as empty
        result = ingest(topic, payload, received_s, rooms)
        seen.append((topic, result))
        return result

    monkeypatch.setattr(loop, "ingest", spy)
    spec = BacktestSpec("thermostat", int(parse_utc("2021-07-10")), 1 / 72, warmup_days=0.0)
    run = run_backtest(spec, WeatherSource(None, 0))
    topics = spec.room.topics(spec.site)
    sent = Counter(topic for topic, _ in seen)
    assert set(sent) == {topics.sensor(name) for name in SENSOR_NAMES} | {
        topics.supply_mode, topics.forecast_weather}
    assert sent[topics.sensor("room_temperature")] == 20 and sent[topics.forecast_weather] == 1
    rejected = [r for _, r in seen if isinstance(r, Rejected)]
    assert {(r.kind, r.reason) for r in rejected} == {("sensor", "empty")}
    assert run.rejected_inputs == len(rejected) == sent[topics.sensor("heat_energy")]
    assert all(isinstance(r, Accepted) for t, r in seen if not t.endswith("/heat_energy"))
