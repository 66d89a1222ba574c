"""The names that tests/conftest.py sorts into the slow tier still name tests and fixtures: a
renamed test or fixture would otherwise drop silently into ``make check``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from conftest import SLOW_FIXTURES, SLOW_TESTS

TESTS = Path(__file__).resolve().parent


def _defines(module: str, name: str) -> bool:
    source = (TESTS / module).read_text(encoding="utf-8")
    return re.search(rf"^def {re.escape(name)}\(", source, re.MULTILINE) is not None


@pytest.mark.parametrize("entry", sorted(SLOW_TESTS))
def test_each_slow_test_entry_names_a_test_function(entry: str) -> None:
    module, _, test = entry.partition("::")
    function = test.partition("[")[0]
    assert function.startswith("test_") and _defines(module, function), entry


@pytest.mark.parametrize("entry", sorted(SLOW_FIXTURES))
def test_each_slow_fixture_entry_names_a_fixture(entry: str) -> None:
    module, _, name = entry.rpartition("::")
    assert _defines(module or "conftest.py", name), entry

