"""The REST API of a running ``serve`` against its own OpenAPI schema, property-based
(schemathesis): requests generated from the schema, valid and invalid, with the right token and
with generated ones; no response is a 5xx, and every response has a documented status code,
content type, headers and a body that matches the documented schema."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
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
