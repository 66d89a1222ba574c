"""The REST API on a runtime without a broker: token rules, override, status, history, metrics,
and what the MQTT input path counts."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.clock import SimClock
from service.config import ApiSettings, RoomSettings, Settings, StoreSettings
from service.runtime import Runtime
from service.topics import sensor_payload

TOKEN = "api-test-token-0123456789"
T0 = 1_625_140_800.0  # 2021-07-01T12:00:00Z


def _runtime(tmp_path: Path, token: str | None) -> Runtime:
    settings = Settings(site="t", rooms=[RoomSettings(name="r1")],
                        store=StoreSettings(path=tmp_path / "s.sqlite"),
                        api=ApiSettings(max_auth_failures_per_minute=5),
                        api_token=token)  # type: ignore[arg-type]
    clock = SimClock(T0, 1.0, 0.0, wall_time=lambda: 0.0)
    return Runtime.create(settings, clock, connect=False)


@pytest.fixture
def api(tmp_path: Path) -> Iterator[tuple[TestClient, Runtime]]:
    runtime = _runtime(tmp_path, TOKEN)
    runtime.rooms["r1"].restore(T0)
    with TestClient(create_app(runtime, manage=False)) as client:
        yield client, runtime
    runtime.store.close()


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def test_health_ready_and_status(api: tuple[TestClient, Runtime]) -> None:
    client, runtime = api
    assert client.get("/health").json()["status"] == "ok"
    ready = client.get("/ready")
    assert ready.status_code == 503 and ready.json()["broker_connected"] is False
    room = client.get("/status").json()["rooms"]["r1"]
    assert room["mode"] == "thermostat" and room["model_loaded"] is False
    assert room["kind"] is None  # no cycle yet
    assert room["signals"]["room_temperature"] == {"value": None, "age_s": None,
                                                   "max_age_s": 120.0, "fresh": False,
                                                   "interval_s": None, "learned": True}
    assert room["topics"]["valve_command"] == "icnn-mpc/t/r1/valve/command"
    runtime.run_cycle(int(T0), T0)
    room = client.get("/status").json()["rooms"]["r1"]
    assert room["kind"] == "commissioning" and room["lifecycle"]["phase"] == "commissioning"
    assert room["reason"].startswith("commissioning: no model yet")
    assert room["last_command"]["mode"] == "thermostat"


def test_every_change_of_state_needs_the_token(api: tuple[TestClient, Runtime]) -> None:
    client, runtime = api
    body = {"reason": "test"}
    assert client.put("/rooms/nope/override", json=body, headers=AUTH).status_code == 404
    assert client.put("/rooms/r1/override", json=body).status_code == 401
    assert client.put("/rooms/r1/override", json=body,
                      headers={"Authorization": "Bearer nope"}).status_code == 401
    assert client.put("/rooms/r1/override", json=body,
                      headers={"Authorization": TOKEN}).status_code == 401
    assert client.delete("/rooms/r1/override").status_code == 401
    assert client.post("/reload").status_code == 401
    assert runtime.rooms["r1"].override is None


def test_override_is_set_audited_and_ended(api: tuple[TestClient, Runtime]) -> None:
    client, runtime = api
    r = client.put("/rooms/r1/override", json={"reason": "cleaning",
                                                "until": "2021-07-01T13:00:00Z"}, headers=AUTH)
    assert r.status_code == 200, r.text
    o = r.json()["override"]
    assert (o["reason"], o["until"], o["actor"]) == ("cleaning", "2021-07-01T13:00:00Z",
                                                     "testclient")
    assert runtime.rooms["r1"].mode == "thermostat"
    assert runtime.rooms["r1"].last_command is not None
    assert client.get("/rooms/r1/override").json()["override"]["reason"] == "cleaning"
    r = client.delete("/rooms/r1/override", headers=AUTH)
    assert r.json()["override"] is None
    assert [e["event"] for e in r.json()["audit"]] == ["override ended", "override set"]
    past = client.put("/rooms/r1/override", json={"until": "2021-07-01T11:00:00Z"}, headers=AUTH)
    naive = client.put("/rooms/r1/override", json={"until": "2021-07-01T14:00:00"}, headers=AUTH)
    assert past.status_code == 422 and naive.status_code == 422


def test_an_override_expires_by_itself(api: tuple[TestClient, Runtime]) -> None:
    client, runtime = api
    client.put("/rooms/r1/override", json={"until": "2021-07-01T12:30:00Z"}, headers=AUTH)
    runtime.run_minute(int(T0) + 1800, T0 + 1800)
    assert runtime.rooms["r1"].override is None
    assert client.get("/rooms/r1/override").json()["audit"][0]["event"] == "override expired"


def test_without_a_token_configured_changes_are_refused(tmp_path: Path) -> None:
    runtime = _runtime(tmp_path, None)
    with TestClient(create_app(runtime, manage=False)) as client:
        r = client.put("/rooms/r1/override", json={}, headers={"Authorization": "Bearer x"})
        assert r.status_code == 403 and "no API token" in r.json()["detail"]
    runtime.store.close()


def test_repeated_failures_are_rate_limited(api: tuple[TestClient, Runtime]) -> None:
    """Wrong tokens from an address get 429 after 5; the right one still passes from there."""
    client, _ = api
    codes = [client.delete("/rooms/r1/override", headers={"Authorization": "Bearer bad"})
             .status_code for _ in range(7)]
    assert codes[:5] == [401] * 5 and codes[5:] == [429, 429]
    assert client.delete("/rooms/r1/override", headers=AUTH).status_code == 200
    assert client.delete("/rooms/r1/override").status_code == 429


def test_the_token_never_shows(api: tuple[TestClient, Runtime],
                               caplog: pytest.LogCaptureFixture) -> None:
    client, runtime = api
    caplog.set_level(logging.DEBUG)
    client.put("/rooms/r1/override", json={"reason": "x"}, headers=AUTH)
    client.put("/rooms/r1/override", json={"reason": "x"}, headers={"Authorization": "Bearer b"})
    runtime.run_cycle(int(T0), T0)
    texts = [client.get(p).text for p in ("/status", "/metrics", "/openapi.json",
                                          "/history?room=r1")]
    texts.append(caplog.text)
    assert all(TOKEN not in t for t in texts)


def test_history_ranges_are_checked(api: tuple[TestClient, Runtime]) -> None:
    client, runtime = api
    runtime.run_cycle(int(T0), T0)
    h = client.get("/history", params={"room": "r1", "since": "2021-07-01T00:00:00Z",
                                       "until": "2021-07-02T00:00:00Z"}).json()
    assert [(d["mode"], d["kind"]) for d in h["decisions"]] == [("thermostat", "commissioning")]
    assert h["readings"][0]["ts"] == "2021-07-01T12:00:00Z"
    assert client.get("/history", params={"room": "x"}).status_code == 404
    bad = client.get("/history", params={"room": "r1", "since": "2021-07-03T00:00:00Z",
                                         "until": "2021-07-02T00:00:00Z"})
    assert bad.status_code == 422


def test_mqtt_input_is_checked_and_counted(api: tuple[TestClient, Runtime]) -> None:
    client, runtime = api
    base = "icnn-mpc/t/r1/sensor/"
    runtime.on_message(base + "room_temperature", sensor_payload(24.0, T0))
    runtime.on_message(base + "room_temperature", sensor_payload(24.0, T0))  # duplicate
    runtime.on_message(base + "room_temperature", b'{"value": NaN, "ts": "2021-07-01T12:00:01Z"}')
    runtime.on_message(base + "room_temperature", b"\xff\xfe")
    runtime.on_message(base + "room_temperature", b'{"value": 500, "ts": "2021-07-01T12:00:02Z"}')
    runtime.on_message(base + "solar_irradiance", sensor_payload(10.0, T0 - 3600))  # stale
    runtime.on_message("icnn-mpc/t/r1/forecast/weather", b"[]")
    runtime.on_message("icnn-mpc/other/room/sensor/room_temperature", b"1")  # not ours: ignored
    metrics = client.get("/metrics").text
    for kind, reason in (("sensor", "duplicate"), ("sensor", "not_finite"),
                         ("sensor", "not_utf8"), ("sensor", "out_of_range"), ("sensor", "stale"),
                         ("forecast", "wrong_type")):
        assert f'icnn_mpc_rejected_payloads_total{{kind="{kind}",reason="{reason}"}} 1.0' \
            in metrics, (kind, reason)
    assert 'icnn_mpc_accepted_payloads_total{kind="sensor"} 1.0' in metrics
    assert runtime.rooms["r1"].inputs.latest("room_temperature").value == 24.0  # type: ignore[union-attr]


def test_refusals_match_the_documented_schemas(api: tuple[TestClient, Runtime]) -> None:
    client, _ = api
    # every 422 has FastAPI's validation shape, the routes' own ones too
    for response in (client.get("/history", params={"room": "r1", "since": "2021-07-03T00:00:00Z",
                                                     "until": "2021-07-02T00:00:00Z"}),
                     client.put("/rooms/r1/override", json={"until": "2021-07-01T14:00:00"},
                                headers=AUTH),
                     client.put("/rooms/r1/override", json={"until": 5}, headers=AUTH)):
        assert response.status_code == 422
        detail = response.json()["detail"]
        assert isinstance(detail, list) and {"loc", "msg", "type"} <= set(detail[0])
    # the end of the datetime range is refused, not a 500 when it is shown
    far = client.put("/rooms/r1/override", json={"until": "9999-12-31T23:59:59-14:00"},
                     headers=AUTH)
    assert far.status_code == 422 and "between" in far.json()["detail"][0]["msg"]
    year = client.put("/rooms/r1/override", json={"until": "2022-07-02T12:00:01Z"}, headers=AUTH)
    assert year.status_code == 422 and "within 366 days" in year.json()["detail"][0]["msg"]
    body = client.put("/rooms/r1/override", content=b"\xff{", headers={
        **AUTH, "Content-Type": "application/json"})
    assert body.status_code in (400, 422)
    schema = client.get("/openapi.json").json()
    put = schema["paths"]["/rooms/{room}/override"]["put"]["responses"]
    assert {"400", "401", "403", "404", "422", "429", "503"} <= set(put)
    assert put["401"]["content"]["application/json"]["schema"]["$ref"].endswith("/Problem")


def test_token_comparison_hides_the_length_too() -> None:
    from service.api.security import token_matches

    assert token_matches(TOKEN, TOKEN)
    for wrong in ("", TOKEN[:-1], TOKEN + "x", "x" + TOKEN[1:], TOKEN * 10, "\udcff"):
        assert not token_matches(wrong, TOKEN)


def test_the_api_reference_is_served_offline(api: tuple[TestClient, Runtime]) -> None:
    """/docs lists every operation of the schema, says which need the token, and loads nothing
    from elsewhere (FastAPI's Swagger UI and ReDoc pages come from a CDN and are off)."""
    client, _ = api
    page = client.get("/docs")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in page.headers["content-security-policy"]
    html = page.text
    assert "<script" not in html and "<link" not in html and "https://" not in html
    schema = client.get("/openapi.json").json()
    for path, item in schema["paths"].items():
        for method in item:
            assert f"<code>{method.upper()} {path}</code>" in html, (method, path)
    override = html.split("<code>PUT /rooms/{room}/override</code>", 1)[1].split("</section>")[0]
    assert "(needs the token)" in override
    health = html.split("<code>GET /health</code>", 1)[1].split("</section>")[0]
    assert "(needs the token)" not in health
    assert client.get("/redoc").status_code == 404
