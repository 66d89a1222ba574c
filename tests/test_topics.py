"""Why a payload is refused: every parser error carries a reason from a bounded set, taken from
the kind of problem and never from the payload's text (a timestamp "banana" is a bad timestamp,
not a non-finite number)."""

from __future__ import annotations

import json

import pytest

from models.signals import SENSOR_NAMES
from service.topics import (
    PAYLOAD_REASONS,
    TOPIC_KINDS,
    PayloadError,
    TopicRoute,
    Topics,
    ValveCommandPayload,
    judge_valve_command,
    parse_forecast,
    parse_sensor,
    parse_supply_mode,
    parse_valve_command,
    route_topic,
    valve_command_payload,
)

T0 = 1_782_907_200.0  # 2026-07-01T12:00:00Z
TS = "2026-07-01T12:00:00Z"


@pytest.mark.parametrize(("payload", "reason"), [
    (b"", "empty"),
    (b"  \n", "empty"),
    (b"\xff\xfe23", "not_utf8"),
    (b"{", "not_json"),
    (b"9" * 5000, "not_json"),
    (b"[" * 100_000, "not_json"),
    (b'"23.4"', "wrong_type"),
    (b"[23.4]", "wrong_type"),
    (b"null", "wrong_type"),
    (json.dumps({"value": "23.4", "ts": TS}).encode(), "wrong_type"),
    (json.dumps({"value": True, "ts": TS}).encode(), "wrong_type"),
    (json.dumps({"value": "nan", "ts": TS}).encode(), "wrong_type"),
    (json.dumps({"value": 23.4}).encode(), "missing_field"),
    (json.dumps({"value": 23.4, "ts": TS, "unit": "C"}).encode(), "unknown_field"),
    (b'{"value": NaN, "ts": "2026-07-01T12:00:00Z"}', "not_finite"),
    (b'{"value": -Infinity, "ts": "2026-07-01T12:00:00Z"}', "not_finite"),
    (b'{"value": 1e400, "ts": "2026-07-01T12:00:00Z"}', "not_finite"),
    (b"Infinity", "not_finite"),
    (json.dumps({"value": 296.5, "ts": TS}).encode(), "out_of_range"),  # kelvin
    (json.dumps({"value": 1e300, "ts": TS}).encode(), "out_of_range"),
    (json.dumps({"value": 23.4, "ts": "banana"}).encode(), "bad_timestamp"),
    (json.dumps({"value": 23.4, "ts": "2026-07-01T12:00:00"}).encode(), "bad_timestamp"),
    (json.dumps({"value": 23.4, "ts": T0}).encode(), "bad_timestamp"),
    (json.dumps({"value": 23.4, "ts": "0001-01-01T00:00:00+14:00"}).encode(), "bad_timestamp"),
])
def test_sensor_rejections_have_their_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(PayloadError) as info:
        parse_sensor("room_temperature", payload, T0)
    assert info.value.reason == reason, str(info.value)
    assert len(str(info.value)) < 1000


def test_other_parsers_and_an_unknown_sensor() -> None:
    def reason(call: object) -> str:
        with pytest.raises(PayloadError) as info:
            call()  # type: ignore[operator]
        return info.value.reason

    assert reason(lambda: parse_sensor("humidity", b"50", T0)) == "unknown_sensor"
    assert reason(lambda: parse_supply_mode(b'"COOLING"', T0)) == "bad_value"
    assert reason(lambda: parse_supply_mode(b"1", T0)) == "wrong_type"
    good = {"ts": ["2026-07-01T12:20:00Z", "2026-07-01T12:40:00Z"],
            "ambient_temperature": [20.0, 21.0], "solar_irradiance": [0.0, 10.0]}
    for change, why in [({"ambient_temperature": [20.0]}, "length_mismatch"),
                        ({"ts": good["ts"][::-1]}, "not_increasing"),
                        ({"ts": []}, "wrong_length"),
                        ({"solar_irradiance": [0.0, -1.0]}, "out_of_range"),
                        ({"ambient_temperature": [20.0, None]}, "wrong_type"),
                        ({"ts": None}, "wrong_type")]:
        assert reason(lambda c=change: parse_forecast(json.dumps({**good, **c}))) == why, change
    assert all(r == r.lower() and " " not in r for r in PAYLOAD_REASONS)


def test_the_command_rule_of_the_contract() -> None:
    """One rule for the simulated room and the backtest's gateway: expiry (cut by the broker's
    MQTT expiry), a ts too far ahead, and (ts, seq) that is not newer than the held command."""
    def command(seq: int, ts_s: float, valid_for_s: float = 2400.0) -> ValveCommandPayload:
        return parse_valve_command(valve_command_payload(0.5, 1200, "mpc", seq, int(ts_s),
                                                         int(ts_s + valid_for_s)))

    now = T0 + 60
    assert judge_valve_command(command(5, T0), now, None, None, 300.0) == (
        "accepted", T0, T0 + 2400)
    assert judge_valve_command(command(5, T0), now, None, 1200.0, 300.0)[2] == now + 1200
    assert judge_valve_command(command(5, T0), now, None, 0.0, 300.0)[0] == "expired"
    assert judge_valve_command(command(5, T0, 60.0), now, None, None, 300.0)[0] == "expired"
    assert judge_valve_command(command(5, now + 301), now, None, None, 300.0)[0] == "future"
    assert judge_valve_command(command(5, now + 299), now, None, None, 300.0)[0] == "accepted"
    assert judge_valve_command(command(5, T0), now, (T0, 5), None, 300.0)[0] == "stale"
    assert judge_valve_command(command(4, T0), now, (T0, 5), None, 300.0)[0] == "stale"
    assert judge_valve_command(command(6, T0), now, (T0, 5), None, 300.0)[0] == "accepted"
    assert judge_valve_command(command(1, T0 + 1), now, (T0, 5), None, 300.0)[0] == "accepted"


HUGE_INTEGERS = ["100000000000000000000", "9223372036854775808", "-9223372036854775809",
                 "9007199254740992", "1" + "0" * 400]


@pytest.mark.parametrize("number", HUGE_INTEGERS)
def test_huge_integers_in_every_numeric_field_are_refused_by_reason(number: str) -> None:
    """Every number the contract takes is bounded: an integer past 2**53 or 64 bits (or one
    float cannot hold) in any numeric field is a PayloadError with a bounded reason."""
    from service.topics import (
        PAYLOAD_REASONS,
        PayloadError,
        parse_forecast,
        parse_sensor,
        parse_valve_command,
    )

    ts, until = '"2026-07-01T12:00:00Z"', '"2026-07-01T13:00:00Z"'
    command = {"duty": "0.5", "period_s": "1200", "mode": '"mpc"', "seq": "1", "ts": ts,
               "valid_until": until}
    cases = [lambda: parse_sensor("room_temperature", number.encode(), 1.78e9),
             lambda: parse_sensor("solar_irradiance",
                                  f'{{"value": {number}, "ts": {ts}}}'.encode(), 1.78e9)]
    for key in ("ambient_temperature", "solar_irradiance"):
        body = {"ts": '["2026-07-01T12:20:00Z"]', "ambient_temperature": "[20]",
                "solar_irradiance": "[0]", key: f"[{number}]"}
        text = "{" + ", ".join(f'"{k}": {v}' for k, v in body.items()) + "}"
        cases.append(lambda text=text: parse_forecast(text.encode()))
    for key in ("duty", "period_s", "seq"):
        fields = {**command, key: number}
        text = "{" + ", ".join(f'"{k}": {v}' for k, v in fields.items()) + "}"
        cases.append(lambda text=text: parse_valve_command(text.encode()))
    for case in cases:
        with pytest.raises(PayloadError) as info:
            case()
        assert info.value.reason in PAYLOAD_REASONS and info.value.reason != "invalid"


def test_a_rooms_topics_route_back_to_its_base_kind_and_sensor_name() -> None:
    """The inverse of ``Topics``: each of a room's command and input topics gives its base, its
    kind and the sensor's name; any other topic gives None."""
    topics = Topics.for_room("nest", "umar-bedroom-1")
    base = topics.base
    for name in SENSOR_NAMES:
        assert route_topic(topics.sensor(name)) == TopicRoute(base, "sensor", name)
    assert route_topic(topics.supply_mode) == TopicRoute(base, "supply_mode", "supply_mode")
    assert route_topic(topics.forecast_weather) == TopicRoute(base, "forecast")
    assert route_topic(topics.valve_command) == TopicRoute(base, "valve_command")
    assert {route.kind for route in (route_topic(topics.supply_mode),
                                     route_topic(topics.forecast_weather),
                                     route_topic(topics.valve_command),
                                     route_topic(topics.sensor("heat_energy")))
            if route is not None} == set(TOPIC_KINDS)
    # a name the contract does not know is still a sensor topic (refused as unknown_sensor)
    assert route_topic(f"{base}/sensor/humidity") == TopicRoute(base, "sensor", "humidity")
    # the name is all after the last /sensor/; the command's levels are tried first
    assert route_topic("a/sensor/b/sensor/c") == TopicRoute("a/sensor/b", "sensor", "c")
    assert route_topic("a/sensor/valve/command") == TopicRoute("a/sensor", "valve_command")
    for other in (topics.controller_status, "icnn-mpc/nest/controller/availability",
                  f"{base}/forecast/other", f"{base}/valve/command/x", ""):
        assert route_topic(other) is None, other
