"""The site broker's security (deploy/mosquitto/) against a real mosquitto started with it.

Who may connect, and who may write and read which topics of the MQTT contract. Every check
reads the broker's own answers: CONNACK and PUBACK reason codes (MQTT 5), and what subscribers
are delivered.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.reasoncodes import ReasonCode

from secure_broker import SecureBroker, Session, local_config, start_secure_broker
from service.topics import STATUS_OFFLINE_PAYLOAD, Topics, sensor_payload, valve_command_payload

pytestmark = pytest.mark.broker

SITE = "testsite"
ROOM = Topics.for_room(SITE, "bedroom-1")
AVAILABILITY = f"icnn-mpc/{SITE}/controller/availability"
NOT_AUTHORIZED = 135
T0 = 1782907200.0  # 2026-07-01T12:00:00Z


@pytest.fixture(scope="module")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureBroker]:
    with start_secure_broker(tmp_path_factory.mktemp("secure-broker")) as started:
        yield started


@pytest.fixture
def sessions(broker: SecureBroker) -> Iterator[dict[str, Session]]:
    """One connected session per user of the ACL, closed after the test."""
    opened = {user: Session(broker, user, password) for user, password in broker.passwords.items()}
    try:
        for user, session in opened.items():
            reason = session.connect()
            assert not reason.is_failure, (user, reason)
        yield opened
    finally:
        for session in opened.values():
            session.close()


def _command(seq: int) -> bytes:
    return valve_command_payload(0.5, 1200, "mpc", seq, T0, T0 + 2400)


def test_every_user_of_the_acl_has_a_password() -> None:
    acl = (Path(__file__).resolve().parents[1] / "deploy" / "mosquitto" / "acl").read_text()
    users = {line.split()[1] for line in acl.splitlines() if line.startswith("user ")}
    assert users == {"controller", "gateway", "weather", "simroom"}


def test_anonymous_clients_and_wrong_passwords_cannot_connect(broker: SecureBroker) -> None:
    other = broker.passwords["gateway"]
    attempts = [
        ("anonymous", None, None),
        ("no password", "controller", None),
        ("empty password", "controller", ""),
        ("wrong password", "controller", broker.passwords["controller"] + "x"),
        ("another user's password", "controller", other),
        ("unknown user", "intruder", other),
    ]
    for what, user, password in attempts:
        session = Session(broker, user, password)
        try:
            reason = session.connect()
        finally:
            session.close()
        assert reason.is_failure, what
        assert reason.value in (134, NOT_AUTHORIZED), (what, reason)  # bad credentials / denied


def test_a_sensor_client_cannot_command_a_valve(broker: SecureBroker,
                                                sessions: dict[str, Session]) -> None:
    listener = Session(broker, "gateway", broker.passwords["gateway"])  # the gateway's rights
    try:
        assert not listener.connect().is_failure
        assert not listener.subscribe(ROOM.valve_command).is_failure
        # the sensor client's command, retained as a real one would be: refused by the broker
        refused = sessions["gateway"].publish(ROOM.valve_command, _command(666), retain=True)
        assert refused.value == NOT_AUTHORIZED, refused
        assert sessions["weather"].publish(ROOM.valve_command, _command(667)).value \
            == NOT_AUTHORIZED
        # the controller's command passes; the broker forwards in order, so anything the
        # sensor client's message had been forwarded as would have arrived first
        assert not sessions["controller"].publish(ROOM.valve_command, _command(1),
                                                  retain=True).is_failure
        listener.wait_for_message(ROOM.valve_command)
        assert [p for _, p, _ in listener.received()] == [_command(1)]
    finally:
        listener.close()
    # a gateway that connects later gets the controller's retained command, nothing else
    late = Session(broker, "gateway", broker.passwords["gateway"])
    try:
        assert not late.connect().is_failure
        late.subscribe(ROOM.valve_command)
        assert late.wait_for_message(ROOM.valve_command) == _command(1)
        assert [(p, r) for _, p, r in late.received()] == [(_command(1), True)]
    finally:
        assert not sessions["controller"].publish(ROOM.valve_command, b"", retain=True).is_failure
        late.close()


#: topic -> the users the ACL lets publish there
WRITERS = {
    ROOM.sensor("room_temperature"): {"gateway", "simroom"},
    f"{ROOM.base}/sensor/supply_mode": {"gateway", "simroom"},
    ROOM.forecast_weather: {"weather", "simroom"},
    ROOM.valve_command: {"controller"},
    ROOM.controller_status: {"controller"},
    AVAILABILITY: {"controller"},
    f"icnn-mpc/{SITE}/other/topic": set(),
}


def test_publish_rights_follow_the_acl(sessions: dict[str, Session]) -> None:
    for topic, writers in WRITERS.items():
        for user, session in sessions.items():
            reason = session.publish(topic, b'{"value": 1}')
            allowed = not reason.is_failure
            assert allowed == (user in writers), (user, topic, reason)
            assert allowed or reason.value == NOT_AUTHORIZED


def test_read_rights_follow_the_acl(broker: SecureBroker,
                                    sessions: dict[str, Session]) -> None:
    readers = {user: Session(broker, user, password)
               for user, password in broker.passwords.items()}
    try:
        for session in readers.values():
            assert not session.connect().is_failure
            for topic in WRITERS:
                session.subscribe(topic)
        sent = [
            ("gateway", ROOM.sensor("room_temperature"), sensor_payload(24.0, T0)),
            ("weather", ROOM.forecast_weather, b"{}"),
            ("controller", ROOM.valve_command, _command(2)),
            ("controller", ROOM.controller_status, b'{"state": "running"}'),
            ("controller", AVAILABILITY, b"online"),  # last: every reader's marker
        ]
        for writer, topic, payload in sent:
            assert not sessions[writer].publish(topic, payload).is_failure, (writer, topic)
        expected = {
            "controller": [t for _, t, _ in sent],
            "gateway": [ROOM.valve_command, ROOM.controller_status, AVAILABILITY],
            "simroom": [ROOM.valve_command, ROOM.controller_status, AVAILABILITY],
            "weather": [],
        }
        for user, topics in expected.items():
            if topics:
                readers[user].wait_for_message(AVAILABILITY)
            else:
                time.sleep(0.3)  # nothing to wait for: the weather source reads nothing
            assert [t for t, _, _ in readers[user].received()] == topics, user
    finally:
        for session in readers.values():
            session.close()


def test_the_controllers_last_will_reaches_the_gateway(broker: SecureBroker) -> None:
    controller = Session(broker, "controller", broker.passwords["controller"])
    gateway = Session(broker, "gateway", broker.passwords["gateway"])
    try:
        assert not controller.connect(will=(AVAILABILITY, STATUS_OFFLINE_PAYLOAD)).is_failure
        assert not controller.publish(AVAILABILITY, b"online", retain=True).is_failure
        assert not gateway.connect().is_failure
        gateway.subscribe(AVAILABILITY)
        assert gateway.wait_for_message(AVAILABILITY) == b"online"
        # the broker publishes the will as if the controller had died (MQTT 5 reason 0x04)
        controller.client.disconnect(
            reasoncode=ReasonCode(PacketTypes.DISCONNECT, "Disconnect with will message"))
        deadline = time.monotonic() + 5.0
        while [p for _, p, _ in gateway.received()] != [b"online", STATUS_OFFLINE_PAYLOAD]:
            assert time.monotonic() < deadline, gateway.received()
            time.sleep(0.02)
    finally:
        controller.close()
        cleaner = Session(broker, "controller", broker.passwords["controller"])
        if not cleaner.connect().is_failure:
            cleaner.publish(AVAILABILITY, b"", retain=True)
        cleaner.close()
        gateway.close()


def test_the_health_check_topic_is_readable_by_the_controller_only(
    sessions: dict[str, Session],
) -> None:
    """deploy/mosquitto/healthcheck.sh reads the retained broker uptime as the controller."""
    topic = "$SYS/broker/uptime"
    for session in sessions.values():
        session.subscribe(topic)
    assert sessions["controller"].wait_for_message(topic).endswith(b"seconds")
    time.sleep(0.2)
    for user in ("gateway", "weather", "simroom"):
        assert not sessions[user].received(), user


def test_the_local_configuration_keeps_every_security_line(broker: SecureBroker) -> None:
    deploy = Path(__file__).resolve().parents[1] / "deploy" / "mosquitto"
    deployed = (deploy / "mosquitto.conf").read_text()
    local = local_config(deployed, broker.port, Path("/tmp/passwd"))
    settings = [line for line in deployed.splitlines() if line and not line.startswith("#")]
    assert "allow_anonymous false" in settings
    assert "per_listener_settings false" in settings
    assert not any(line.startswith("allow_anonymous true") for line in local.splitlines())
    kept = {line for line in settings
            if line.split()[0] not in ("listener", "password_file", "acl_file", "persistence",
                                       "persistence_location", "autosave_interval")}
    assert kept <= set(local.splitlines())
    assert f"acl_file {deploy / 'acl'}" in local.splitlines()
    with pytest.raises(ValueError, match="container path"):
        local_config(deployed + "cafile /mosquitto/config/ca.crt\n", 1, Path("/tmp/passwd"))
