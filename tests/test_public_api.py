"""The public surface of each package: ``__all__`` in its ``__init__``, every name typed and
resolving to its module's object, and importing a package costs nothing until a name is used."""

from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("models.icnn", "models.control", "service")


def _typed_imports(package: str) -> dict[str, str]:
    """name -> module of the ``if TYPE_CHECKING:`` imports of the package's ``__init__``."""
    source = (ROOT / package.replace(".", "/") / "__init__.py").read_text(encoding="utf-8")
    found: dict[str, str] = {}
    for node in ast.parse(source).body:
        if isinstance(node, ast.If) and ast.unparse(node.test) == "TYPE_CHECKING":
            for stmt in node.body:
                assert isinstance(stmt, ast.ImportFrom) and stmt.module is not None
                found.update({alias.name: stmt.module for alias in stmt.names})
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_is_typed_and_resolves(package: str) -> None:
    module = importlib.import_module(package)
    typed = _typed_imports(package)
    assert module._EXPORTS == typed  # the types mypy sees are the objects the code gets
    assert sorted(module.__all__) == sorted(typed) and len(typed) >= 20
    for name, where in typed.items():
        assert getattr(module, name) is getattr(importlib.import_module(where), name), name
    assert set(module.__all__) <= set(dir(module))
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        module.not_a_name  # noqa: B018


def _loaded_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport json, sys\n"
                          "print(json.dumps(sorted(sys.modules)))"],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    return {name.split(".")[0] for name in json.loads(out.stdout.splitlines()[-1])}


def test_importing_a_package_imports_nothing_heavy() -> None:
    loaded = _loaded_after("import models.icnn, models.control, service")
    assert not loaded & {"torch", "scipy", "fastapi", "paho", "apscheduler"}


def test_the_prediction_names_do_not_bring_torch() -> None:
    loaded = _loaded_after("from models.icnn import ICNN, Horizon, load, schema_for\n"
                           "from models.control import decide, solve")
    assert "torch" not in loaded and "scipy" in loaded
