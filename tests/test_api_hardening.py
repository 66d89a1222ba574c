"""The REST API against what an attacker sends: forged X-Forwarded-For, huge and streamed bodies,
times at the ends of the calendar, numbers JSON has not, long strings, wrong tokens by the dozen
(docs/api-security.md).

Every answer is a short 4xx without a traceback, an echo of the input or the token; a body over
the limit is refused before it is read or the token is checked; the client address is the TCP
peer's unless a trusted proxy names it; a right token passes where wrong ones are locked out.
The app is tested in process, uvicorn in a thread, and a real ``serve`` process (for its memory).
"""

from __future__ import annotations

import importlib
import json
import logging
import pkgutil
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from conftest import Broker
from service.api import security
from service.api.app import create_app
from service.api.deps import StrictJsonRoute
from service.cli.serve import uvicorn_config
from service.clock import SimClock
from service.config import ApiSettings, RoomSettings, Settings, StoreSettings, load_settings
from service.runtime import Runtime
from service_harness import TOKEN as SERVE_TOKEN
from service_harness import Serve, TimeBase, free_port, write_config
from test_api import AUTH, T0, TOKEN, _runtime

SHORT = 2048  # bytes: the most any refusal's body may have
JSON = {"Content-Type": "application/json"}


@pytest.fixture
def runtime(tmp_path: Path) -> Iterator[Runtime]:
    runtime = _runtime(tmp_path, TOKEN)
    runtime.rooms["r1"].restore(T0)
    yield runtime
    runtime.store.close()


@pytest.fixture
def client(runtime: Runtime) -> Iterator[TestClient]:
    with TestClient(create_app(runtime, manage=False), raise_server_exceptions=False) as c:
        yield c


def _short_refusal(response: httpx.Response, *codes: int) -> None:
    assert response.status_code in codes, (response.status_code, response.text[:300])
    assert len(response.content) < SHORT, len(response.content)
    assert "Traceback" not in response.text and 'File "' not in response.text
    assert "detail" in response.json()


# -- times -------------------------------------------------------------------------------------

ENDS = ["0001-01-01T00:00:00Z", "0001-01-01T12:00:00Z", "0001-01-01T00:00:00+14:00",
        "0001-01-01T00:00:00-14:00", "9999-12-31T23:59:59Z", "9999-12-31T23:59:59+14:00",
        "9999-12-31T23:59:59-14:00", "9999-12-31T00:00:00Z", "1969-12-31T23:59:59Z",
        "3000-01-01T00:00:00Z"]


@pytest.mark.parametrize("when", ENDS)
def test_times_at_the_ends_of_the_calendar_are_refused(
        client: TestClient, when: str, caplog: pytest.LogCaptureFixture) -> None:
    """Alone, as since or until, in pairs a day apart: 422, never a 500 from the arithmetic."""
    caplog.set_level(logging.WARNING)
    queries = [{"room": "r1", "until": when}, {"room": "r1", "since": when},
               {"room": "r1", "since": when, "until": when}]
    for q in queries:
        _short_refusal(client.get("/history", params=q), 422)
    for since, until in ((when, when), ("9999-12-31T00:00:00Z", "9999-12-31T23:59:59Z"),
                         (when, "2021-07-01T00:00:00Z"), ("2021-07-01T00:00:00Z", when)):
        _short_refusal(client.get("/dashboard/band", params={
            "room": "r1", "since": since, "until": until}), 422)
    _short_refusal(client.put("/rooms/r1/override", json={"until": when}, headers=AUTH), 422)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_times_inside_the_range_still_work(client: TestClient) -> None:
    for since, until in (("1970-01-01T00:00:00Z", "1970-01-02T00:00:00+14:00"),
                         ("2999-12-31T00:00:00Z", "2999-12-31T23:59:59.999999Z")):
        assert client.get("/history", params={"room": "r1", "since": since,
                                              "until": until}).status_code == 200
        assert client.get("/dashboard/band", params={"room": "r1", "since": since,
                                                     "until": until}).status_code == 200


@pytest.mark.parametrize("until", [
    1_625_144_400, 1_625_144_400.5, "1625144400", "1625144400.0", True, [], {},
    "2021-07-01T13:00:00", "2021-07-01", "13:00:00Z", "2021-07-01T13:00:00+0200",
    "20210701T130000Z", "2021-W26-4T13:00:00Z", "2021-07-01T13:00:00 UTC",
    "2021-07-01T11:00:00Z",  # the past
    "2021-07-01T12:00:00Z",  # now
    "2022-07-02T12:00:01Z",  # 366 days and a second ahead
])
def test_an_override_until_is_an_iso_time_with_an_offset(client: TestClient, until: Any) -> None:
    """No epoch numbers or numeric strings, no naive times: an ISO 8601 string with an offset
    or Z, after now, at most 366 days ahead."""
    _short_refusal(client.put("/rooms/r1/override", json={"until": until}, headers=AUTH), 422)


@pytest.mark.parametrize("until", ["2021-07-01T13:00:00Z", "2021-07-01T15:00:00+02:00",
                                   "2021-07-01T13:00:00.000Z", "2021-07-01t13:00:00z",
                                   "2022-07-02T12:00:00Z"])
def test_an_override_until_in_iso_form_is_taken(client: TestClient, until: str) -> None:
    r = client.put("/rooms/r1/override", json={"until": until}, headers=AUTH)
    assert r.status_code == 200, r.text


# -- JSON and strings --------------------------------------------------------------------------

@pytest.mark.parametrize("body", [
    b'{"reason":"t","until":NaN}', b'{"reason":"t","until":Infinity}',
    b'{"reason":"t","until":-Infinity}', b'{"reason":NaN}', b'{"reason":"t","until":1e400}',
    b'{"reason":"t","until":-1e999}', b'{"reason":[NaN]}', b'NaN', b'Infinity'])
def test_numbers_json_has_not_are_refused(client: TestClient, body: bytes,
                                          runtime: Runtime) -> None:
    """Python's parser takes NaN and Infinity (and 1e400 as infinity); JSON has neither: a 422
    like any malformed body, with the token and without."""
    for headers in ({**AUTH, **JSON}, JSON):
        r = client.put("/rooms/r1/override", content=body, headers=headers)
        _short_refusal(r, 422)
        assert r.json()["detail"][0]["type"] == "json_invalid"
    assert runtime.rooms["r1"].override is None


def test_validation_errors_do_not_echo_the_input(client: TestClient) -> None:
    long_reason = "r" * 5000
    key = "k" * 10_000
    cases = [
        client.put("/rooms/r1/override", json={"reason": long_reason}, headers=AUTH),
        client.put("/rooms/r1/override", json={key: 1}, headers=AUTH),
        client.put("/rooms/r1/override", json={f"k{i}": i for i in range(500)}, headers=AUTH),
        client.put("/rooms/r1/override", json={"reason": "a\nforged log line"}, headers=AUTH),
        client.put("/rooms/r1/override", json={"reason": ""}, headers=AUTH),
        client.get("/rooms/" + "x" * 5000 + "/override"),
        client.get("/history", params={"room": "x" * 10_000}),
        client.get("/dashboard/band", params={"room": "r1", "since": "y" * 10_000,
                                              "until": "2021-07-01T00:00:00Z"}),
    ]
    for r in cases:
        _short_refusal(r, 422)
        assert long_reason not in r.text and key[:100] not in r.text and "x" * 100 not in r.text
        assert "y" * 100 not in r.text and "input" not in r.json()["detail"][0]
        assert {"loc", "msg", "type"} == set(r.json()["detail"][0])
    assert len(cases[2].json()["detail"]) <= 10


def test_every_route_with_a_body_parses_strict_json() -> None:
    import service.api.routes as package

    routes = [r for info in pkgutil.iter_modules(package.__path__)
              for r in importlib.import_module(f"{package.__name__}.{info.name}").router.routes
              if isinstance(r, APIRoute) and r.body_field is not None]
    assert routes and all(isinstance(r, StrictJsonRoute) for r in routes), routes


# -- body size ---------------------------------------------------------------------------------

def test_a_body_over_the_limit_is_refused_before_the_token(client: TestClient,
                                                           runtime: Runtime) -> None:
    """413 whether the token is right, wrong or missing, the body declared or streamed; no
    failed token check is counted for it (the body is refused first)."""
    limit = security.MAX_BODY_BYTES
    big = json.dumps({"reason": "x" * limit}).encode()
    ten_mb = json.dumps({"reason": "x" * 10_000_000}).encode()

    def chunks() -> Iterator[bytes]:
        for _ in range(64):
            yield b" " * 1024

    for headers in (AUTH, {"Authorization": "Bearer wrong"}, {}):
        for content in (big, ten_mb, chunks()):
            r = client.put("/rooms/r1/override", content=content, headers={**headers, **JSON})
            _short_refusal(r, 413)
            assert "x" * 100 not in r.text
    assert runtime.metrics.auth_failures._value.get() == 0  # type: ignore[attr-defined]
    fits = json.dumps({"reason": "y" * 200}).encode() + b" " * (limit - 220)
    assert client.put("/rooms/r1/override", content=fits,
                      headers={**AUTH, **JSON}).status_code == 200


# -- the token and its limit ---------------------------------------------------------------------

def test_a_right_token_passes_while_wrong_ones_are_locked_out(
        client: TestClient, runtime: Runtime, monkeypatch: pytest.MonkeyPatch) -> None:
    wrong = {"Authorization": "Bearer wrong"}
    codes = [client.delete("/rooms/r1/override", headers=wrong).status_code for _ in range(5)]
    assert codes == [401] * 5
    for _ in range(3):
        assert client.put("/rooms/r1/override", json={"reason": "operator"},
                          headers=AUTH).status_code == 200
        assert client.delete("/rooms/r1/override", headers=wrong).status_code == 429
        assert client.delete("/rooms/r1/override").status_code == 429
        assert client.post("/reload", headers={"Authorization": f"Basic {TOKEN}"}
                           ).status_code == 429
    assert client.delete("/rooms/r1/override", headers=AUTH).status_code == 200
    assert runtime.metrics.auth_failures._value.get() == 5  # type: ignore[attr-defined]
    later = time.monotonic() + 61  # the 429s did not count: a minute after the five, 401 again
    monkeypatch.setattr(security, "time", SimpleNamespace(monotonic=lambda: later))
    assert client.delete("/rooms/r1/override", headers=wrong).status_code == 401


def test_the_token_never_shows_in_refusals_or_the_log(
        client: TestClient, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    near = [f"Bearer {TOKEN}x", f"Bearer x{TOKEN}", f"Basic {TOKEN}", TOKEN,
            f"Bearer {TOKEN} {TOKEN}", f"Token {TOKEN}", f"Bearer {TOKEN[:-1]}"]
    answers = [client.put("/rooms/r1/override", json={"reason": "t"},
                          headers={"Authorization": value}) for value in near * 2]
    assert {a.status_code for a in answers} == {401, 429}
    answers += [
        client.put("/rooms/r1/override", json={"until": 5}, headers=AUTH),
        client.put("/rooms/r1/override", content=b'{"until":NaN}', headers={**AUTH, **JSON}),
        client.put("/rooms/r1/override", content=b"\xff{", headers={**AUTH, **JSON}),
        client.put("/rooms/r1/override", content=b"x" * 20_000, headers={**AUTH, **JSON}),
        client.put("/rooms/nope/override", json={}, headers=AUTH),
        client.put("/rooms/" + "n" * 100 + "/override", json={}, headers=AUTH),
        client.get("/history", params={"room": "r1", "until": "0001-01-01T00:00:00+14:00"},
                   headers=AUTH),
    ]
    for a in answers:
        assert a.status_code < 500
        assert TOKEN not in a.text and TOKEN not in str(a.headers), a.text
    assert TOKEN not in caplog.text


def test_an_unforeseen_error_is_a_short_500(runtime: Runtime) -> None:
    app = create_app(runtime, manage=False)

    @app.get("/fails")
    def fails() -> None:
        raise RuntimeError(f"an internal detail {TOKEN}")

    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/fails")
    assert r.status_code == 500 and r.json() == {"detail": "internal error"}
    assert "internal detail" not in r.text and "Traceback" not in r.text


def test_forwarded_headers_mean_nothing_to_the_app(client: TestClient) -> None:
    """Only uvicorn (for a trusted proxy) reads X-Forwarded-For: the app's actor is the peer."""
    r = client.put("/rooms/r1/override", json={"reason": "t"},
                   headers={**AUTH, "X-Forwarded-For": "203.0.113.9", "Forwarded": "for=1.2.3.4",
                            "X-Real-IP": "198.51.100.1"})
    assert r.json()["override"]["actor"] == "testclient"
    for i in range(8):
        client.delete("/rooms/r1/override", headers={
            "Authorization": "Bearer wrong", "X-Forwarded-For": f"198.51.100.{i}"})
    assert client.delete("/rooms/r1/override", headers={
        "Authorization": "Bearer wrong", "X-Forwarded-For": "198.51.100.200"}).status_code == 429


# -- trusted proxies ---------------------------------------------------------------------------

def test_trusted_proxies_are_addresses_or_networks(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    ok = ApiSettings(trusted_proxies=["172.18.0.1", "10.8.0.0/24", "::1", "fd00::/8"])
    assert ok.trusted_proxies == ["172.18.0.1", "10.8.0.0/24", "::1", "fd00::/8"]
    assert ApiSettings().trusted_proxies == []
    for bad in ("*", "proxy.local", "10.8.0.1/24", "0.0.0.0/0", "::/0", "", " 10.0.0.1",
                "10.0.0.256", "x" * 10_000):
        with pytest.raises(ValueError, match="trusted_proxies") as refused:
            ApiSettings(trusted_proxies=[bad])
        assert len(str(refused.value)) < 1000
    monkeypatch.setenv("ICNN_MPC_API__TRUSTED_PROXIES", '["172.18.0.1"]')
    assert load_settings(None).api.trusted_proxies == ["172.18.0.1"]
    config = tmp_path / "c.toml"
    config.write_text('[api]\ntrusted_proxies = ["*"]\n')
    monkeypatch.delenv("ICNN_MPC_API__TRUSTED_PROXIES")
    with pytest.raises(Exception, match="trusted_proxies"):
        load_settings(config)


def test_uvicorn_trusts_no_forwarded_header_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FORWARDED_ALLOW_IPS", "*")  # uvicorn's own switch: ignored
    config = uvicorn_config(object(), ApiSettings())
    assert config.proxy_headers is False
    config = uvicorn_config(object(), ApiSettings(trusted_proxies=["10.8.0.0/24"]))
    assert config.proxy_headers is True and config.forwarded_allow_ips == ["10.8.0.0/24"]


@contextmanager
def _uvicorn(tmp_path: Path, trusted: list[str]) -> Iterator[tuple[httpx.Client, Runtime]]:
    """The app under uvicorn in a thread, configured as ``serve`` configures it."""
    port = free_port()
    settings = Settings(site="t", rooms=[RoomSettings(name="r1")],
                        store=StoreSettings(path=tmp_path / f"s{port}.sqlite"),
                        api=ApiSettings(port=port, max_auth_failures_per_minute=5,
                                        trusted_proxies=trusted),
                        api_token=TOKEN)  # type: ignore[arg-type]
    runtime = Runtime.create(settings, SimClock(T0, 1.0, 0.0, wall_time=lambda: 0.0),
                             connect=False)
    runtime.rooms["r1"].restore(T0)
    server = uvicorn.Server(uvicorn_config(create_app(runtime, manage=False), settings.api))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.02)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as http:
            yield http, runtime
    finally:
        server.should_exit = True
        thread.join(10)
        runtime.store.close()


def _failures_from_rotating_addresses(http: httpx.Client, n: int) -> list[int]:
    return [http.delete("/rooms/r1/override", headers={
        "Authorization": "Bearer wrong", "X-Forwarded-For": f"198.51.100.{i}"}).status_code
        for i in range(n)]


def _actor(http: httpx.Client, forwarded: str) -> str:
    r = http.put("/rooms/r1/override", json={"reason": "t"},
                 headers={**AUTH, "X-Forwarded-For": forwarded})
    assert r.status_code == 200, r.text
    actor: str = r.json()["override"]["actor"]
    assert r.json()["audit"][0]["actor"] == actor
    return actor


def test_a_trusted_proxy_names_the_client(tmp_path: Path) -> None:
    with _uvicorn(tmp_path, ["127.0.0.1"]) as (http, _):
        assert _actor(http, "203.0.113.9") == "203.0.113.9"
        assert _actor(http, "203.0.113.9, 127.0.0.1") == "203.0.113.9"  # the proxy's own hop
        assert _failures_from_rotating_addresses(http, 30) == [401] * 30  # 30 clients


@pytest.mark.parametrize("trusted", [[], ["10.0.0.0/8"], ["::1"]])
def test_an_untrusted_peer_cannot_name_another_address(tmp_path: Path,
                                                       trusted: list[str]) -> None:
    with _uvicorn(tmp_path, trusted) as (http, _):
        codes = _failures_from_rotating_addresses(http, 30)
        assert codes == [401] * 5 + [429] * 25
        assert _actor(http, "203.0.113.9") == "127.0.0.1"


# -- a real serve ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def served(mosquitto_broker: Broker, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Serve]:
    """``serve`` with the defaults of [api] (10 failures a minute, no trusted proxy)."""
    tmp = tmp_path_factory.mktemp("hardening")
    api_port = free_port()
    config = write_config(tmp / "controller.toml", broker_port=mosquitto_broker.port,
                          api_port=api_port, store=tmp / "store.sqlite", site="hardening",
                          rooms=[{"name": "r1"}])
    serve = Serve(config, TimeBase.now("2021-07-05T10:00:00Z", 1.0), api_port,
                  tmp / "serve.log")
    try:
        serve.wait_healthy()
        yield serve
    finally:
        serve.stop()
        log = serve.output()
        assert "Traceback" not in log, log[-3000:]
        assert SERVE_TOKEN not in log


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _send_body(port: int, head: bytes, chunk: bytes, total: int) -> tuple[bytes, float, int]:
    """Send ``head``, then up to ``total`` bytes of ``chunk`` while the server reads them; the
    answer, the seconds from the head to the answer, and the bytes sent."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        start = time.monotonic()
        sock.sendall(head)
        sent = 0
        sock.settimeout(0.0)
        answer = b""
        while sent < total:
            try:
                answer = sock.recv(4096)
                break  # the answer, or b"" for a connection closed without one
            except BlockingIOError:
                pass
            except OSError:
                break
            try:
                sent += sock.send(chunk)
            except BlockingIOError:
                time.sleep(0.001)
            except OSError:  # the server closed the connection after its answer
                break
        sock.settimeout(10)
        try:
            while b"\r\n\r\n" not in answer:
                more = sock.recv(4096)
                if not more:
                    break
                answer += more
        except OSError:
            pass
        return answer, time.monotonic() - start, sent


@pytest.mark.slow
def test_a_100_mb_body_is_refused_at_once_and_never_held(served: Serve) -> None:
    """Unauthenticated: a declared 100 MB answered 413 before the body is sent, then sent
    anyway; a chunked 100 MB likewise. The server's resident memory stays within 20 MB."""
    port = int(served.url.rsplit(":", 1)[1])
    pid = served.proc.pid
    total = 100_000_000
    before = _rss_kib(pid)
    head = (b"PUT /rooms/r1/override HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\n\r\n" % total)
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        start = time.monotonic()
        sock.sendall(head)
        declared = sock.recv(4096)
        declared_s = time.monotonic() - start
    assert declared.startswith(b"HTTP/1.1 413"), declared
    answer, streamed_s, streamed = _send_body(port, head, b"a" * 65536, total)
    assert answer.startswith(b"HTTP/1.1 413"), answer
    chunk = b"a" * 65536
    answer, chunked_s, chunked = _send_body(
        port, head.replace(b"Content-Length: %d" % total, b"Transfer-Encoding: chunked"),
        b"%x\r\n" % len(chunk) + chunk + b"\r\n", total)
    assert answer.startswith(b"HTTP/1.1 413"), answer
    time.sleep(0.5)
    after = _rss_kib(pid)
    print(f"413 to a declared 100 MB in {declared_s * 1000:.1f} ms; sent anyway: answered after "
          f"{streamed:,} bytes in {streamed_s * 1000:.1f} ms; chunked: after {chunked:,} bytes "
          f"in {chunked_s * 1000:.1f} ms; RSS {before / 1024:.1f} -> {after / 1024:.1f} MB")
    assert declared_s < 1.0
    assert streamed < 10_000_000 and chunked < 10_000_000
    assert after - before < 20 * 1024, (before, after)
    assert served.http.get("/health").status_code == 200


@pytest.mark.slow
def test_a_10_mb_reason_is_refused_short(served: Serve) -> None:
    body = json.dumps({"reason": "x" * 10_000_000})
    for headers in (served.auth(), {}):
        r = served.http.put("/rooms/r1/override", content=body, headers={**headers, **JSON})
        _short_refusal(r, 413)
    r = served.http.put("/rooms/r1/override", json={"reason": "x" * 5000},
                        headers=served.auth())
    _short_refusal(r, 422)
    assert "x" * 100 not in r.text


@pytest.mark.slow
def test_forged_forwarded_for_neither_escapes_the_limit_nor_the_audit(served: Serve) -> None:
    """30 wrong tokens, each with another X-Forwarded-For: 10 are 401, then 429 (the limit is
    the peer's); the right token still passes, and the audit names the peer."""
    http = served.http
    codes = [http.delete("/rooms/r1/override", headers={
        "Authorization": "Bearer wrong", "X-Forwarded-For": f"198.51.100.{i}"}).status_code
        for i in range(30)]
    assert codes == [401] * 10 + [429] * 20, codes
    r = http.put("/rooms/r1/override", json={"reason": "forged"},
                 headers={**served.auth(), "X-Forwarded-For": "203.0.113.9"})
    assert r.status_code == 200, r.text
    assert r.json()["override"]["actor"] == "127.0.0.1"
    assert {e["actor"] for e in r.json()["audit"]} == {"127.0.0.1"}
    assert http.delete("/rooms/r1/override", headers=served.auth()).status_code == 200
