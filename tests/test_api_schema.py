"""The REST API of a running ``serve`` against its own OpenAPI schema, property-based
(schemathesis): requests generated from the schema, valid and invalid, with the right token and
with generated ones; no response is a 5xx, and every response has a documented status code,
content type, headers and a body that matches the documented schema.

Then every parameter and body field of the schema with the classes of inputs that generation
from the schema seldom reaches (hypothesis): times over the whole calendar with every offset and
in forms that are not ISO 8601, strings around and far past their bounds and with control
characters, numbers JSON has not, and forged X-Forwarded-For headers. Each answer is
documented, below 500, and, where it refuses, short and without a traceback.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from conftest import Broker
from service_harness import TOKEN, Serve, TimeBase, free_port, wait_for, write_config

pytestmark = pytest.mark.slow  # a real serve or many generated files: 10-60 s

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_headers_conformance, response_schema_conformance]
EXAMPLES = settings(max_examples=40, deadline=None, database=None, derandomize=True,
                    suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def running(mosquitto_broker: Broker, model_pair: list[Path],
            tmp_path_factory: pytest.TempPathFactory) -> Iterator[Serve]:
    tmp = tmp_path_factory.mktemp("api-schema")
    api_port = free_port()
    config = write_config(
        tmp / "controller.toml", broker_port=mosquitto_broker.port, api_port=api_port,
        store=tmp / "store.sqlite", site="schema",
        # generated wrong tokens should meet 401, not the rate limit, for most of the run
        sections={"api": {"max_auth_failures_per_minute": 10000}},
        rooms=[{"name": "r1", "models": [str(p) for p in model_pair]}, {"name": "r2"}])
    serve = Serve(config, TimeBase.now("2021-07-05T10:00:00Z", 60.0), api_port,
                  tmp / "serve.log")
    try:
        serve.wait_healthy()
        # a few cycles first, so that status, history and plans have content to validate
        wait_for(lambda: serve.status("r2")["last_command"] is not None, 60, "a first cycle")
        yield serve
    finally:
        serve.stop()
        log = serve.output()
        assert "Traceback" not in log, log[-3000:]
        assert TOKEN not in log


def _run_all(running: Serve, headers: dict[str, str] | None) -> tuple[list[str], Counter[int]]:
    """Every operation of the schema with valid and with invalid requests (where it has
    something to make invalid): the failures, and the status codes seen."""
    api = schemathesis.openapi.from_url(f"{running.url}/openapi.json")
    failures: list[str] = []
    seen: Counter[int] = Counter()
    operations = [result.ok() for result in api.get_all_operations()]
    assert len(operations) >= 9, [op.label for op in operations]
    for operation in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

            @EXAMPLES
            @given(case=operation.as_strategy(generation_mode=mode))
            def run(case: Any) -> None:
                response = case.call_and_validate(base_url=running.url, headers=headers,
                                                  checks=CHECKS)
                seen[response.status_code] += 1

            try:
                run()
            except Unsatisfiable:  # no parameter or body to make invalid (GET /health)
                assert mode == GenerationMode.NEGATIVE, operation.label
            except BaseException as exc:  # a group of failures is a BaseExceptionGroup
                if isinstance(exc, KeyboardInterrupt):
                    raise
                failures.append(f"{operation.label} ({mode.value}): {exc}"[:3000])
    return failures, seen


def test_with_the_token(running: Serve) -> None:
    failures, seen = _run_all(running, {"Authorization": f"Bearer {TOKEN}"})
    print("with the token:", dict(sorted(seen.items())))
    assert not failures, "\n\n".join(failures)
    assert seen[200] > 20 and seen[422] > 10 and seen[404] > 10


def test_with_generated_headers(running: Serve) -> None:
    failures, seen = _run_all(running, None)
    print("with generated headers:", dict(sorted(seen.items())))
    assert not failures, "\n\n".join(failures)
    assert seen[401] > 10


def test_the_token_never_shows(running: Serve) -> None:
    """After the runs above (right and wrong tokens by the hundred): not in any page of the API
    (nor in the log, checked when the service stops)."""
    http = running.http
    for path in ("/status", "/metrics", "/openapi.json", "/docs", "/history?room=r1",
                 "/rooms/r1/override", "/health", "/ready"):
        text = http.get(path).text
        assert TOKEN not in text and TOKEN[5:-5] not in text, path


# -- classes of inputs ---------------------------------------------------------------------------

def _offset(minutes: int) -> str:
    return f"{'+' if minutes >= 0 else '-'}{abs(minutes) // 60:02d}:{abs(minutes) % 60:02d}"


#: ISO 8601 over the whole calendar, every offset (and none), other separators; the calendar's
#: ends; epoch numbers as strings; forms that are not ISO 8601
TIMES = st.one_of(
    st.builds(lambda d, sep, zone: d.isoformat(sep=sep) + zone,
              st.datetimes(min_value=datetime(1, 1, 1), max_value=datetime(9999, 12, 31)),
              st.sampled_from(["T", "t", " "]),
              st.one_of(st.sampled_from(["Z", "z", "", "+14:00", "-14:00"]),
                        st.integers(-(23 * 60 + 59), 23 * 60 + 59).map(_offset))),
    st.sampled_from(["0001-01-01T00:00:00+14:00", "0001-01-01T12:00:00Z",
                     "9999-12-31T23:59:59-14:00", "9999-12-31T23:59:59Z",
                     "1970-01-01T00:00:00Z", "2999-12-31T23:59:59Z", "3000-01-01T00:00:00Z",
                     "2021-07-01", "20210701T120000Z", "2021-07-01T12:00:00+0200",
                     "2021-07-01T24:00:00Z", "2021-02-30T00:00:00Z"]),
    st.integers(-10**13, 10**13).map(str),
    st.floats().map(str),
)
#: strings around a bound of ``max_length`` and far past it, control characters, unicode
def _strings(max_length: int) -> st.SearchStrategy[str]:
    return st.one_of(
        st.integers(0, 3).map(lambda k: "s" * (max_length - 1 + k)),
        st.sampled_from([max_length * 10, 5000, 20_000]).map(lambda n: "x" * n),
        st.text(max_size=max_length + 5),
        st.text(st.characters(max_codepoint=0x20), min_size=1, max_size=20),
    )


#: JSON text of a body value: JSON's own, and what Python's parser takes but JSON has not
RAW_NUMBERS = st.one_of(
    st.sampled_from(["NaN", "Infinity", "-Infinity", "1e400", "-1e999", "1" + "0" * 5000,
                     '"\\udcff"', '"\\u0000"', "[NaN]", '{"a": Infinity}', "[" * 200,
                     "null", "true", "[]", "{}"]),
    st.floats(allow_nan=False, allow_infinity=False).map(json.dumps),
    st.integers().map(str),
)
BY_CLASS = settings(EXAMPLES, max_examples=100)
GOOD = {"room": "r1", "since": "2021-07-05T00:00:00Z", "until": "2021-07-05T06:00:00Z"}


def _fields(schema: dict[str, Any], operation: dict[str, Any]) -> list[tuple[str, str, dict]]:
    """(where, name, schema) of every path and query parameter and body property."""
    def plain(s: dict[str, Any]) -> dict[str, Any]:
        return next((a for a in s.get("anyOf", []) if a.get("type") != "null"), s)

    fields = [(p["in"], p["name"], plain(p["schema"])) for p in operation.get("parameters", [])
              if p["in"] in ("path", "query")]
    ref = (operation.get("requestBody", {}).get("content", {}).get("application/json", {})
           .get("schema", {}).get("$ref"))
    if ref:
        body = schema["components"]["schemas"][ref.rsplit("/", 1)[-1]]
        fields += [("body", name, plain(s)) for name, s in body["properties"].items()]
    return fields


def _value(field: dict[str, Any]) -> st.SearchStrategy[str]:
    if field.get("format") == "date-time":
        return TIMES
    return _strings(int(field.get("maxLength", 64)))


def _request(path: str, fields: list[tuple[str, str, dict]], target: tuple[str, str],
             value: str, raw: str | None) -> tuple[str, dict[str, str], bytes | None]:
    """The URL, query and body with ``value`` (or the JSON text ``raw``) in the target field
    and good values elsewhere."""
    query: dict[str, str] = {}
    body: dict[str, str] = {}
    for where, name, _ in fields:
        given = value if (where, name) == target else GOOD.get(name)
        if where == "path":
            path = path.replace(f"{{{name}}}", quote(str(given or "r1"), safe=""))
        elif where == "query" and given is not None:
            query[name] = given
        elif where == "body" and (where, name) == target:
            body[name] = value
    if not any(where == "body" for where, _, _ in fields):
        return path, query, None
    members = [f"{json.dumps(k)}:{json.dumps(v)}" for k, v in body.items()]
    if raw is not None:
        members = [f"{json.dumps(target[1])}:{raw}"]
    return path, query, ("{" + ",".join(members) + "}").encode()


def _probe(http: httpx.Client, path: str, method: str, operation: dict[str, Any],
           fields: list[tuple[str, str, dict]], seen: Counter[int]) -> None:
    """One operation: a field, a value of its class, the right or a wrong token, a forged
    X-Forwarded-For; raises the failures hypothesis found."""
    documented = {int(code) for code in operation["responses"]}
    has_body = any(where == "body" for where, _, _ in fields)

    @BY_CLASS
    @given(data=st.data())
    def run(data: Any) -> None:
        where, name, field = data.draw(st.sampled_from(fields))
        value = data.draw(_value(field))
        raw = data.draw(st.one_of(st.none(), RAW_NUMBERS)) if where == "body" else None
        url, query, body = _request(path, fields, (where, name), value, raw)
        forged = data.draw(st.booleans())
        headers = {"Authorization": "Bearer wrong" if forged else f"Bearer {TOKEN}",
                   "X-Forwarded-For": data.draw(st.ip_addresses()).exploded}
        if has_body:
            headers["Content-Type"] = "application/json"
        r = http.request(method.upper(), url, params=query, content=body, headers=headers)
        seen[r.status_code] += 1
        assert r.status_code < 500 and r.status_code in documented, (r.status_code,
                                                                     r.text[:300])
        if r.status_code >= 400:
            assert len(r.content) < 2048 and "Traceback" not in r.text, r.text[:300]
            assert "detail" in r.json()
        if forged and 401 in documented:  # refused, for whatever reason comes first
            assert r.status_code >= 400, r.status_code
        if r.status_code == 200 and method == "put":
            assert r.json()["override"]["actor"] == "127.0.0.1"

    run()


def test_inputs_by_class(running: Serve) -> None:
    """Every field of every operation, each class of input; with the right token and with
    wrong ones, behind forged X-Forwarded-For headers (a wrong token is never let through, and
    the audit names the peer)."""
    schema = httpx.get(f"{running.url}/openapi.json").json()
    seen: Counter[int] = Counter()
    failures: list[str] = []
    for path, item in schema["paths"].items():
        for method, operation in item.items():
            fields = _fields(schema, operation)
            if not fields:
                continue
            try:
                _probe(running.http, path, method, operation, fields, seen)
            except BaseException as exc:  # a group of failures is a BaseExceptionGroup
                if isinstance(exc, KeyboardInterrupt):
                    raise
                failures.append(f"{method.upper()} {path}: {exc}"[:3000])
    print("inputs by class:", dict(sorted(seen.items())))
    assert not failures, "\n\n".join(failures)
    assert seen[422] > 50 and seen[200] > 0
