"""The names that tests/conftest.py sorts into the slow tier still name tests and fixtures: a
renamed test or fixture would otherwise drop silently into ``make check``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from conftest import (
    CONTAINER_MODULE,
    LIVE_FIXTURES,
    LIVE_MODULES,
    LIVE_TESTS,
    SLOW_FIXTURES,
    SLOW_TESTS,
)

TESTS = Path(__file__).resolve().parent


def _defines(module: str, name: str) -> bool:
    source = (TESTS / module).read_text(encoding="utf-8")
    return re.search(rf"^def {re.escape(name)}\(", source, re.MULTILINE) is not None


@pytest.mark.parametrize("entry", sorted(SLOW_TESTS | LIVE_TESTS))
def test_each_slow_test_entry_names_a_test_function(entry: str) -> None:
    module, _, test = entry.partition("::")
    function = test.partition("[")[0]
    assert function.startswith("test_") and _defines(module, function), entry


@pytest.mark.parametrize("entry", sorted(SLOW_FIXTURES | LIVE_FIXTURES))
def test_each_slow_fixture_entry_names_a_fixture(entry: str) -> None:
    module, _, name = entry.rpartition("::")
    assert _defines(module or "conftest.py", name), entry



@pytest.mark.parametrize("module", sorted(LIVE_MODULES | {CONTAINER_MODULE}))
def test_each_grouped_module_exists(module: str) -> None:
    assert (TESTS / module).is_file(), module


def test_live_tests_are_slow_and_grouped(request: pytest.FixtureRequest) -> None:
    """Only slow tests are in an xdist group (``make check`` runs two workers without groups),
    and every slow test of a module that starts the live service is in the ``live`` group."""
    grouped = [item for item in request.session.items
               if any(True for _ in item.iter_markers("xdist_group"))]
    assert all(item.get_closest_marker("slow") is not None for item in grouped)
    live = {item.nodeid for item in grouped
            if any(mark.args == ("live",) for mark in item.iter_markers("xdist_group"))}
    for item in request.session.items:
        source = item.path.read_text(encoding="utf-8")
        starts_serve = "Serve(" in source or "live_site(" in source
        if starts_serve and item.get_closest_marker("slow") is not None:
            assert item.nodeid in live, item.nodeid
