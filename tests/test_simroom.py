"""The MQTT contract, the simulated clock and the simulated room as a device on a real broker."""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from models.errors import ConfigError, DataError
from models.room.disturbances import DisturbanceProcess, Disturbances, SensorFaults
from models.room.plant import Room, RoomParameters
from models.signals import SENSOR_NAMES
from secure_broker import SecureBroker, make_tls_files, start_secure_broker
from service.cli import CommandError, main
from service.cli.sim_room import PASSWORD_FILE_VARIABLE, PASSWORD_VARIABLE, mqtt_password
from service.clock import SimClock
from service.simroom.device import SimRoomDevice, SimRoomSettings
from service.topics import (
    STATUS_OFFLINE_PAYLOAD,
    PayloadError,
    Topics,
    command_expiry_s,
    forecast_payload,
    parse_controller_status,
    parse_forecast,
    parse_sensor,
    parse_valve_command,
    sensor_payload,
    ts_seconds,
    valve_command_payload,
)
from service_harness import free_port

REPO = Path(__file__).resolve().parents[1]


class Broker(Protocol):
    """What the ``mosquitto_broker`` fixture yields."""

    host: str
    port: int


T0 = 1782907200.0  # 2026-07-01T12:00:00Z


# -- topics ------------------------------------------------------------------------------------


def test_topic_names() -> None:
    topics = Topics.for_room("nest", "umar-bedroom")
    assert topics.base == "icnn-mpc/nest/umar-bedroom"
    assert topics.sensor("room_temperature") == "icnn-mpc/nest/umar-bedroom/sensor/room_temperature"
    assert topics.forecast_weather == "icnn-mpc/nest/umar-bedroom/forecast/weather"
    assert topics.valve_command == "icnn-mpc/nest/umar-bedroom/valve/command"
    assert topics.controller_status == "icnn-mpc/nest/umar-bedroom/controller/status"
    assert topics.sensor_name(topics.sensor("heat_energy")) == "heat_energy"
    assert topics.sensor_name(topics.valve_command) is None
    for bad in ("", "/a", "a/", "a//b", "a/+/b", "a/#"):
        with pytest.raises(DataError, match="base topic"):
            Topics(bad)
    with pytest.raises(DataError, match="unknown sensor 'humidity'"):
        topics.sensor("humidity")
    assert command_expiry_s(1200) == 2400
    assert command_expiry_s(1200, speed=1000) == 3


def test_sensor_payloads() -> None:
    payload = sensor_payload(23.4, T0)
    assert json.loads(payload) == {"value": 23.4, "ts": "2026-07-01T12:00:00Z"}
    assert parse_sensor("room_temperature", payload, 0.0).value == 23.4
    bare = parse_sensor("heat_energy", b"-0.012", T0 + 5)
    assert bare.value == -0.012 and ts_seconds(bare.ts) == T0 + 5
    for bad, message in [
        (b'{"value": NaN, "ts": "2026-07-01T12:00:00Z"}', "finite"),
        (b'{"value": 23, "ts": "2026-07-01T12:00:00"}', "time zone"),
        (b'{"value": 23, "ts": "noon"}', "ts"),
        (b'{"value": "23", "ts": "2026-07-01T12:00:00Z"}', "expected a number"),
        (b'{"value": 23, "ts": "2026-07-01T12:00:00Z", "unit": "C"}', "unit"),
        (b"\xff", "not JSON"),
        (b"[]", "payload"),
    ]:
        with pytest.raises(PayloadError, match=message):
            parse_sensor("room_temperature", bad, T0)
    with pytest.raises(PayloadError, match=r"sensor/solar_irradiance: value: -5\.0 outside"):
        parse_sensor("solar_irradiance", b"-5", T0)


def test_forecast_and_command_payloads() -> None:
    times = [T0 + 1200 * k for k in range(1, 4)]
    forecast = parse_forecast(forecast_payload(times, [20.0, 21.0, 22.0], [0.0, 10.0, 20.0]))
    assert forecast.times_s() == times
    for bad, message in [
        ({"ts": ["2026-07-01T12:20:00Z"], "ambient_temperature": [1, 2],
          "solar_irradiance": [0]}, "ambient_temperature has 2 values"),
        ({"ts": ["2026-07-01T12:20:00Z", "2026-07-01T12:00:00Z"], "ambient_temperature": [1, 2],
          "solar_irradiance": [0, 0]}, "strictly increasing"),
        ({"ts": ["2026-07-01T12:20:00Z"], "ambient_temperature": [1],
          "solar_irradiance": [-3]}, "solar_irradiance.0"),
    ]:
        with pytest.raises(PayloadError, match=message):
            parse_forecast(json.dumps(bad))
    command = valve_command_payload(0.42, 1200, "mpc", 17, T0, T0 + 2400)
    assert json.loads(command) == {"duty": 0.42, "period_s": 1200, "mode": "mpc", "seq": 17,
                                   "ts": "2026-07-01T12:00:00Z",
                                   "valid_until": "2026-07-01T12:40:00Z"}
    assert parse_valve_command(command).duty == 0.42
    for text, message in [
        (command.replace(b"0.42", b"NaN"), "duty"),
        (command.replace(b"0.42", b"1.01"), "duty"),
        (command.replace(b"0.42", b"true"), "duty"),
        (command.replace(b"1200", b"20"), "period_s"),
        (command.replace(b"17", b"-1"), "seq"),
        (command.replace(b"12:40", b"11:40"), "valid_until must be after ts"),
        (b'{"duty": 0.5}', "period_s: Field required"),
    ]:
        with pytest.raises(PayloadError, match=message):
            parse_valve_command(text)


def test_parsers_raise_payload_errors_on_pathological_input() -> None:
    good = json.loads(valve_command_payload(0.42, 1200, "mpc", 17, T0, T0 + 2400))
    text = json.dumps(good)
    for payload, message in [
        (text.replace('"seq": 17', '"seq": ' + "9" * 5000), "not JSON"),  # > 4300 digits
        ("[" * 100_000 + "]" * 100_000, "not JSON"),  # nested too deep
        (json.dumps({**good, "valid_until": "9999-12-31T23:59:59-14:00"}), "valid_until.*range"),
        (json.dumps({**good, "ts": "0001-01-01T00:00:00+14:00"}), "ts.*range"),
        # epoch numbers are not the contract's timestamps (seconds? milliseconds?)
        (json.dumps({**good, "ts": T0}), "ts.*ISO 8601"),
        (json.dumps({**good, "ts": str(int(T0))}), "ts.*ISO 8601"),
    ]:
        with pytest.raises(PayloadError, match=message):
            parse_valve_command(payload)
    with pytest.raises(PayloadError, match="not JSON"):
        parse_sensor("room_temperature", "9" * 5000, T0)
    with pytest.raises(PayloadError, match="ts"):
        parse_sensor("room_temperature", json.dumps({"value": 1.0, "ts": T0 * 1000}), T0)
    with pytest.raises(PayloadError, match="ts"):
        parse_forecast(json.dumps({"ts": [T0 + 1200], "ambient_temperature": [1.0],
                                   "solar_irradiance": [0.0]}))


def test_controller_status_and_last_will() -> None:
    assert parse_controller_status(STATUS_OFFLINE_PAYLOAD).state == "offline"
    status = parse_controller_status(b'{"state": "running", "mode": "mpc", "cycles": 3}')
    assert status.state == "running" and status.model_extra == {"cycles": 3}
    with pytest.raises(PayloadError, match="state"):
        parse_controller_status(b'{"mode": "mpc"}')


# -- clock -------------------------------------------------------------------------------------


@dataclass
class FakeWall:
    now: float

    def __call__(self) -> float:
        return self.now


def test_clock_anchor_rounds_down_to_the_minute_and_is_shared() -> None:
    wall = FakeWall(1_700_000_005.0)
    a = SimClock.create("2021-07-01T00:00:00Z", speed=60.0, wall_time=wall)
    assert a.anchor_wall_s == 1_699_999_980.0
    wall.now += 30.0  # a second process, started later in the same minute
    b = SimClock.create("2021-07-01T00:00:00Z", speed=60.0, wall_time=wall)
    assert a.now_s() == b.now_s() == 1625097600.0 + 60.0 * 55.0
    c = SimClock.create("2021-07-01T00:00:00Z", 60.0, "2023-11-14T22:13:00Z", wall_time=wall)
    assert c.anchor_wall_s == 1_699_999_980.0
    real = SimClock.create(wall_time=wall)
    assert real.now_s() == pytest.approx(wall.now)
    assert a.wall_for(a.now_s() + 600.0) == pytest.approx(wall.now + 10.0)


def test_clock_errors_and_sleep() -> None:
    with pytest.raises(ConfigError, match="speed"):
        SimClock(0.0, speed=0.0)
    with pytest.raises(ConfigError, match="--clock-start"):
        SimClock.create("yesterday")
    clock = SimClock(start_s=T0, speed=1000.0, anchor_wall_s=time.time())
    started = time.monotonic()
    assert clock.sleep_until(clock.now_s() + 50.0)  # 50 simulated seconds: 50 ms
    assert 0.03 < time.monotonic() - started < 1.0
    stop = threading.Event()
    stop.set()
    assert not clock.sleep_until(clock.now_s() + 1e6, stop)


def test_sleep_until_honours_stop_when_behind_the_clock() -> None:
    # a loop that cannot keep up asks only for instants already past; it must still stop
    clock = SimClock(start_s=T0, speed=1000.0, anchor_wall_s=time.time())
    stop = threading.Event()
    assert clock.sleep_until(clock.now_s() - 60.0, stop)
    stop.set()
    assert not clock.sleep_until(clock.now_s() - 60.0, stop)


# -- the device without a broker ---------------------------------------------------------------


def _device(**settings: Any) -> SimRoomDevice:
    clock = SimClock(start_s=T0, speed=1.0, anchor_wall_s=0.0, wall_time=FakeWall(0.0))
    return SimRoomDevice(SimRoomSettings(base="test/unit", warmup_days=0.0, **settings), clock)


def _deliver(device: SimRoomDevice, payload: bytes) -> None:
    message = mqtt.MQTTMessage(topic=device.topics.valve_command.encode())
    message.payload = payload
    device._on_message(mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2), None,
                       message)


def test_device_rejects_malformed_commands_counting_and_logging_each(
    caplog: pytest.LogCaptureFixture,
) -> None:
    device = _device()
    good = json.loads(valve_command_payload(0.5, 1200, "mpc", 1, T0, T0 + 3600))

    def variant(**changes: object) -> bytes:
        return json.dumps({**good, **changes}).encode()

    bad = [
        b"not json", b"\xff\xfe", b"", b"null", b"[0.5, 1200]", b"0.5", b'"duty"', b"true",
        b"[" * 100_000 + b"]" * 100_000,
        variant(duty=math.nan), variant(duty=math.inf), variant(duty=-0.1), variant(duty=2),
        variant(duty="0.5"), variant(duty=True), variant(duty=None),
        json.dumps(good).replace('"duty": 0.5', '"duty": 1e400').encode(),
        json.dumps(good).replace('"seq": 1', '"seq": ' + "9" * 5000).encode(),
        variant(period_s=1200.5), variant(period_s="1200"), variant(period_s=10**30),
        variant(seq=-1), variant(seq=1.0), variant(mode="party"), variant(extra=1),
        variant(seq=2**53), variant(seq=10**20), variant(seq=9223372036854775000),
        variant(mode="test"), variant(mode="override"), variant(mode="fallback"),
        variant(ts=T0), variant(ts=str(int(T0))), variant(ts="2026-07-01T12:00:00"),
        variant(valid_until="9999-12-31T23:59:59-14:00"), variant(valid_until=T0 - 60),
        json.dumps({k: v for k, v in good.items() if k != "valid_until"}).encode(),
    ]
    with caplog.at_level(logging.WARNING, logger="service.simroom.device"):
        for payload in bad:
            _deliver(device, payload)
        _deliver(device, variant())
    counters = device.counters()
    assert counters.commands_rejected == len(bad)
    assert counters.commands_accepted == 1
    rejections = [r for r in caplog.records if r.getMessage().startswith("rejected valve command")]
    assert len(rejections) == len(bad)
    assert all(r.levelno == logging.WARNING for r in caplog.records)


def test_device_orders_commands_by_ts_then_seq() -> None:
    device = _device()

    def send(seq: int, ts: float) -> None:
        _deliver(device, valve_command_payload(0.5, 1200, "mpc", seq, ts, T0 + 3600))

    send(5, T0 - 60)
    send(4, T0 - 60)  # the same second, an older seq: stale
    send(5, T0 - 60)  # a re-delivered copy (a retained command after a reconnect): stale
    send(6, T0 - 60)
    send(9, T0 - 120)  # an older ts: stale
    send(0, T0)  # a restarted controller counting from 0 again, but newer
    counters = device.counters()
    assert (counters.commands_accepted, counters.commands_stale) == (3, 3)


@dataclass
class FakeClient:
    """Records what the device publishes."""

    messages: list[tuple[str, bytes]] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def publish(self, topic: str, payload: bytes, qos: int = 0, retain: bool = False,
                properties: Properties | None = None) -> None:
        self.messages.append((topic, payload))
        if sum(t.endswith("/heat_energy") for t, _ in self.messages) >= 2:
            self.stop.set()


def test_device_does_not_publish_the_incomplete_first_interval() -> None:
    device = _device(publish_interval_s=1200)
    # the clock is a day ahead, so the loop runs as fast as it can and must still stop
    device.clock = SimClock(start_s=T0 + 86400, anchor_wall_s=time.time())
    start = int(T0) + 7 * 60  # seven minutes into a 20-minute interval
    room = Room(replace(RoomParameters(), mode="cooling"))
    client = FakeClient()
    device._loop(client, room, DisturbanceProcess(Disturbances(), 0),  # type: ignore[arg-type]
                 SensorFaults(Disturbances(), 0, 1200), start, client.stop)
    stamps = [ts_seconds(parse_sensor("heat_energy", p, 0.0).ts)
              for t, p in client.messages if t.endswith("/heat_energy")]
    assert stamps == [T0 + 2400, T0 + 3600]


# -- the device on a real broker ---------------------------------------------------------------

SPEED = 1800.0


@dataclass
class Recorder:
    """Subscribes to a base topic and keeps every message with its arrival."""

    broker: Broker
    base: str
    username: str | None = None
    password: str | None = None
    messages: list[tuple[str, bytes, bool]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.client = mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2,
                                  protocol=mqtt.MQTTv5)
        if self.username is not None:
            self.client.username_pw_set(self.username, self.password)
        subscribed = threading.Event()
        self.client.on_message = self._on_message
        self.client.on_subscribe = lambda *args: subscribed.set()
        self.client.connect(self.broker.host, self.broker.port)
        self.client.loop_start()
        self.client.subscribe(f"{self.base}/#", qos=1)
        assert subscribed.wait(5.0)

    def _on_message(self, client: mqtt.Client, userdata: object, message: mqtt.MQTTMessage) -> None:
        with self.lock:
            self.messages.append((message.topic, bytes(message.payload), bool(message.retain)))

    def sensor(self, name: str) -> list[tuple[float, float]]:
        """(end of interval, value) of every message of one sensor so far."""
        topic = f"{self.base}/sensor/{name}"
        with self.lock:
            found = [p for t, p, _ in self.messages if t == topic]
        readings = [parse_sensor(name, p, 0.0) for p in found]
        return [(ts_seconds(r.ts), r.value) for r in readings]

    def energy_by_minute(self) -> dict[float, float]:
        """heat_energy by the start of its minute."""
        return {ts - 60.0: v for ts, v in self.sensor("heat_energy")}

    def publish(self, payload: bytes, *, expiry_s: int | None = None, retain: bool = True) -> None:
        properties = None
        if expiry_s is not None:
            properties = Properties(PacketTypes.PUBLISH)
            properties.MessageExpiryInterval = expiry_s
        info = self.client.publish(f"{self.base}/valve/command", payload, qos=1, retain=retain,
                                   properties=properties)
        info.wait_for_publish(5.0)

    def close(self) -> None:
        clear = self.client.publish(f"{self.base}/valve/command", b"", qos=1, retain=True)
        clear.wait_for_publish(5.0)
        self.client.loop_stop()
        self.client.disconnect()


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@contextmanager
def _device_running(device: SimRoomDevice) -> Iterator[None]:
    stop = threading.Event()
    errors: list[BaseException] = []

    def target() -> None:
        try:
            device.run(stop)
        except BaseException as exc:  # surfaced in the test
            errors.append(exc)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(10.0)
    assert not thread.is_alive()
    assert not errors, errors


@pytest.fixture
def running_device(
    mosquitto_broker: Broker, request: pytest.FixtureRequest
) -> Iterator[tuple[SimRoomDevice, Recorder]]:
    base = f"test/simroom/{request.node.name}"
    recorder = Recorder(mosquitto_broker, base)
    clock = SimClock(start_s=T0 - 2 * 3600, speed=SPEED, anchor_wall_s=time.time())  # 12:00 local
    device = SimRoomDevice(
        SimRoomSettings(host=mosquitto_broker.host, port=mosquitto_broker.port, base=base,
                        warmup_days=0.0),
        clock,
        params=replace(RoomParameters(), mode="cooling", initial_temperature_c=27.0),
    )
    try:
        with _device_running(device):
            yield device, recorder
    finally:
        recorder.close()


@pytest.mark.broker
def test_device_publishes_sensors_and_forecast(
    running_device: tuple[SimRoomDevice, Recorder],
) -> None:
    device, recorder = running_device
    _wait(lambda: all(len(recorder.sensor(n)) >= 3 for n in SENSOR_NAMES), 10.0, "sensors")
    now = device.clock.now_s()
    for name in SENSOR_NAMES:
        stamps = [ts for ts, _ in recorder.sensor(name)]
        assert all(ts % 60 == 0 for ts in stamps)
        assert all(b - a == 60 for a, b in itertools.pairwise(stamps))
        assert now - 600 < stamps[-1] <= now + 60  # in the simulated time base
    forecasts = [p for t, p, _ in recorder.messages if t.endswith("/forecast/weather")]
    assert forecasts
    forecast = parse_forecast(forecasts[0])
    times = forecast.times_s()
    assert len(times) >= 72 and times[1] - times[0] == 1200 and times[0] % 1200 == 0
    assert times[-1] - times[0] >= 24 * 3600
    # before any command the thermostat cools the warm room at full power
    assert all(v < 0 for v in recorder.energy_by_minute().values())


@pytest.mark.broker
def test_device_executes_commands_and_falls_back(
    running_device: tuple[SimRoomDevice, Recorder],
) -> None:
    device, recorder = running_device
    clock = device.clock
    _wait(lambda: len(recorder.energy_by_minute()) >= 2, 10.0, "first minutes")

    # a valid duty of 0.25: five of every twenty minutes open, exactly
    sent = clock.now_s()
    recorder.publish(valve_command_payload(0.25, 1200, "mpc", 1, sent, sent + 7200),
                     expiry_s=command_expiry_s(1200, SPEED))
    period = (math.floor((sent + 60) / 1200) + 1) * 1200
    _wait(lambda: period + 1200 - 60 in recorder.energy_by_minute(), 10.0, "a full period")
    energy = recorder.energy_by_minute()
    minutes = [energy[period + 60 * k] for k in range(20)]
    assert all(e < 0 for e in minutes[:5]), minutes
    assert all(e == 0.0 for e in minutes[5:]), minutes

    # expired, malformed, NaN, out-of-range and stale commands are refused; the device lives on
    now = clock.now_s()
    recorder.publish(valve_command_payload(1.0, 1200, "mpc", 2, now - 1200, now - 600),
                     retain=False)
    for bad in (b"not json", b'{"duty": NaN, "period_s": 1200}', b"",
                valve_command_payload(0.5, 1200, "mpc", 3, now, now + 600).replace(b"0.5", b"7"),
                valve_command_payload(0.5, 1200, "mpc", 4, now, now + 600)
                .replace(b"1200", b"1200.5")):
        recorder.publish(bad, retain=False)
    recorder.publish(valve_command_payload(0.9, 1200, "mpc", 5, sent - 300, now + 600),
                     retain=False)
    _wait(lambda: device.counters().commands_stale >= 1, 5.0, "the stale command (sent last)")
    counters = device.counters()
    assert counters.commands_expired == 1
    assert counters.commands_rejected == 5
    assert counters.commands_stale == 1
    assert counters.commands_accepted == 1

    # a closed valve until valid_until, then the thermostat takes over (the room is warm)
    sent = clock.now_s()
    until = sent + 1500
    recorder.publish(valve_command_payload(0.0, 1200, "mpc", 6, sent, until), expiry_s=600)
    _wait(lambda: max(recorder.energy_by_minute()) >= until + 300, 10.0, "expiry of valid_until")
    energy = recorder.energy_by_minute()
    held = [e for t, e in energy.items() if sent + 120 <= t < until - 60]
    after = [e for t, e in energy.items() if t >= until]
    assert held and all(e == 0.0 for e in held)
    assert after and all(e < 0 for e in after)

    # MQTT message expiry (wall-clock seconds) ends a command too: 1 s = 1800 simulated s
    sent = clock.now_s()
    recorder.publish(valve_command_payload(0.0, 1200, "mpc", 7, sent, sent + 36000), expiry_s=1)
    _wait(lambda: max(recorder.energy_by_minute()) >= sent + 1800 + 300, 10.0, "message expiry")
    energy = recorder.energy_by_minute()
    held = [e for t, e in energy.items() if sent + 120 <= t < sent + 1500]
    after = [e for t, e in energy.items() if t >= sent + 1800 + 60]
    assert held and all(e == 0.0 for e in held)
    assert after and all(e < 0 for e in after)
    assert device.counters().commands_accepted == 3


@pytest.mark.broker
def test_sim_room_command_stops_cleanly_on_sigterm(mosquitto_broker: Broker) -> None:
    base = "test/simroom/cli"
    recorder = Recorder(mosquitto_broker, base)
    try:
        code, output = _sim_room_until_sigterm(
            ["--host", mosquitto_broker.host, "--port", str(mosquitto_broker.port), "--base", base,
             "--speed", "600", "--clock-start", "2021-07-01T10:00:00Z", "--warmup-days", "0"],
            {**os.environ, "PYTHONPATH": str(REPO)}, recorder)
    finally:
        recorder.close()
    assert code == 0, output.decode()
    assert b"received SIGTERM" in output


def _sim_room_until_sigterm(argv: list[str], env: dict[str, str],
                            recorder: Recorder) -> tuple[int, bytes]:
    """``icnn-mpc sim-room`` with ``argv`` as a process, stopped by SIGTERM once ``recorder``
    has its first room temperature (killed if it is still running after that): its exit status
    and its output."""
    process = subprocess.Popen([sys.executable, "-m", "service.cli", "sim-room", *argv],
                               cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               env=env)
    try:
        _wait(lambda: len(recorder.sensor("room_temperature")) >= 1, 20.0, "a sensor message")
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    return process.returncode, output


def test_sim_room_command_reports_an_unreachable_broker(
    capsys: pytest.CaptureFixture[str],
) -> None:
    port = free_port()
    rc = main(["sim-room", "--port", str(port), "--warmup-days", "0"])
    assert rc == 2
    assert f"127.0.0.1:{port}" in capsys.readouterr().err


# -- broker authentication and TLS ------------------------------------------------------------


def test_the_broker_password_comes_from_the_environment_or_a_file(tmp_path: Path) -> None:
    secret = tmp_path / "mqtt_simroom_password"
    assert mqtt_password({}) is None
    assert mqtt_password({PASSWORD_VARIABLE: "s3cret-value"}) == "s3cret-value"
    assert mqtt_password({PASSWORD_VARIABLE: ""}) is None  # compose's empty default
    for content in (b"s3cret-value", b"s3cret-value\n", b"s3cret-value\r\n"):
        secret.write_bytes(content)
        assert mqtt_password({PASSWORD_FILE_VARIABLE: str(secret)}) == "s3cret-value"
    secret.write_bytes(b"two words\n")
    assert mqtt_password({PASSWORD_FILE_VARIABLE: str(secret)}) == "two words"
    both = {PASSWORD_VARIABLE: "s3cret-value", PASSWORD_FILE_VARIABLE: str(secret)}
    for environ, message in [
        (both, "only one of ICNN_MPC_MQTT_PASSWORD and ICNN_MPC_MQTT_PASSWORD_FILE"),
        ({PASSWORD_FILE_VARIABLE: str(tmp_path / "absent")}, "cannot read .*absent"),
    ]:
        with pytest.raises(CommandError, match=message) as caught:
            mqtt_password(environ)
        assert "s3cret" not in str(caught.value)
    for content, message in [(b"", "is empty"), (b"\n", "is empty"),
                             (b"\xff\xfe", "not UTF-8")]:
        secret.write_bytes(content)
        with pytest.raises(CommandError, match=f"{PASSWORD_FILE_VARIABLE}: .*{message}"):
            mqtt_password({PASSWORD_FILE_VARIABLE: str(secret)})


def test_settings_keep_the_password_out_of_their_repr(tmp_path: Path) -> None:
    settings = SimRoomSettings(username="simroom", password="s3cret-value")
    assert "simroom" in repr(settings) and "s3cret" not in repr(settings)
    ca_file = tmp_path / "ca.crt"
    for kwargs, message in [
        ({"password": "s3cret-value"}, "password needs a username"),
        ({"username": ""}, "username must not be empty"),
        ({"ca_file": ca_file}, "ca_file is only used with tls"),
        ({"tls": True, "ca_file": ca_file}, "ca_file .*ca.crt is not a file"),
    ]:
        with pytest.raises(ConfigError, match=message):
            SimRoomSettings(**kwargs)  # type: ignore[arg-type]


def test_sim_room_wants_a_username_with_a_password(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv(PASSWORD_VARIABLE, "s3cret-value")
    monkeypatch.delenv(PASSWORD_FILE_VARIABLE, raising=False)
    assert main(["sim-room", "--warmup-days", "0"]) == 2
    err = capsys.readouterr().err
    assert "no --username" in err and "s3cret" not in err and len(err.splitlines()) == 1


@pytest.fixture(scope="module")
def site_broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureBroker]:
    """A broker with the site's password authentication and ACL (deploy/mosquitto/), and a
    second listener with TLS."""
    with start_secure_broker(tmp_path_factory.mktemp("site-broker"), with_tls=True) as broker:
        yield broker


@pytest.mark.broker
@pytest.mark.parametrize("tls", [False, True], ids=["plain", "tls"])
def test_the_device_logs_in_and_obeys_the_controller(site_broker: SecureBroker,
                                                     tls: bool) -> None:
    base = f"test/simroom/login-{'tls' if tls else 'plain'}"
    controller = Recorder(site_broker, base, "controller", site_broker.passwords["controller"])
    if tls and (site_broker.tls is None or site_broker.tls_port is None):
        pytest.skip("openssl is not installed")
    port = site_broker.tls_port if tls and site_broker.tls_port else site_broker.port
    settings = SimRoomSettings(
        host=site_broker.host, port=port, base=base, username="simroom",
        password=site_broker.passwords["simroom"], tls=tls,
        ca_file=site_broker.tls.ca_file if site_broker.tls and tls else None, warmup_days=0.0)
    clock = SimClock(start_s=T0, speed=SPEED, anchor_wall_s=time.time())
    device = SimRoomDevice(settings, clock)
    try:
        with _device_running(device):
            # the controller user reads what the simroom user may publish
            _wait(lambda: all(controller.sensor(n) for n in SENSOR_NAMES), 10.0, "sensors")
            _wait(lambda: any(t.endswith("/forecast/weather") for t, _, _ in controller.messages),
                  5.0, "the forecast")
            # and the simroom user receives the controller's command
            now = clock.now_s()
            controller.publish(valve_command_payload(0.0, 1200, "mpc", 1, now, now + 7200))
            _wait(lambda: device.counters().commands_accepted == 1, 5.0, "the command")
    finally:
        controller.close()


@pytest.mark.broker
def test_sim_room_logs_in_with_a_password_file(site_broker: SecureBroker) -> None:
    """The command as the compose file runs it: --username, the password in a secret file."""
    base = "test/simroom/cli-login"
    recorder = Recorder(site_broker, base, "controller", site_broker.passwords["controller"])
    password_file = site_broker.secrets_dir / "mqtt_simroom_password"
    env = {k: v for k, v in os.environ.items() if k != PASSWORD_VARIABLE}
    try:
        code, output = _sim_room_until_sigterm(
            ["--host", site_broker.host, "--port", str(site_broker.port), "--base", base,
             "--username", "simroom", "--speed", "600", "--clock-start",
             "2021-07-01T10:00:00Z", "--warmup-days", "0"],
            {**env, "PYTHONPATH": str(REPO), PASSWORD_FILE_VARIABLE: str(password_file)},
            recorder)
    finally:
        recorder.close()
    assert code == 0, output.decode()
    assert site_broker.passwords["simroom"].encode() not in output


@pytest.mark.broker
def test_sim_room_reports_a_refused_login_in_one_line(
    site_broker: SecureBroker, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.delenv(PASSWORD_VARIABLE, raising=False)
    monkeypatch.delenv(PASSWORD_FILE_VARIABLE, raising=False)
    plain = ["sim-room", "--host", site_broker.host, "--port", str(site_broker.port),
             "--warmup-days", "0"]
    wrong = site_broker.passwords["simroom"] + "x"
    junk_ca = tmp_path / "junk.crt"
    junk_ca.write_text("not a certificate\n")
    cases = [
        (plain, None, f"{site_broker.host}:{site_broker.port} refused the connection without "
         "a username: Not authorized"),
        ([*plain, "--username", "simroom"], wrong, "refused the connection as 'simroom'"),
        ([*plain, "--ca-file", str(junk_ca)], None, "ca_file"),
    ]
    if site_broker.tls_port is not None:  # a certificate from another CA
        other_ca = make_tls_files(tmp_path / "other-ca").ca_file
        cases.append((["sim-room", "--host", site_broker.host, "--port",
                       str(site_broker.tls_port), "--ca-file", str(other_ca), "--warmup-days",
                       "0"], None, "certificate verify failed"))
    for argv, password, message in cases:
        if password is not None:
            monkeypatch.setenv(PASSWORD_VARIABLE, password)
        started = time.monotonic()
        assert main(argv) == 2
        assert time.monotonic() - started < 5.0  # not the 10 s connect timeout
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
        assert wrong not in err
        monkeypatch.delenv(PASSWORD_VARIABLE, raising=False)
