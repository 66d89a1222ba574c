"""The layout rules: models/ never reaches the world; the controller's path needs no torch; no
module of models/, service/ or benchmarks/ imports itself back through others."""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import models

ROOT = Path(__file__).resolve().parents[1]
#: the trees whose import graph must have no cycle
PACKAGES = ("models", "service", "benchmarks")

FORBIDDEN_IN_MODELS = (
    "service",
    "paho",
    "fastapi",
    "starlette",
    "apscheduler",
    "sqlite3",
    "uvicorn",
)
#: What a controller process imports to predict and optimise: torch must not come with it.
CONTROLLER_PATH = (
    "models.icnn.network",
    "models.icnn.features",
    "models.icnn.rollout",
    "models.control.mpc",
    "models.control.solvers",
    "models.icnn.artifact",
    "models.control.comfort",
    "models.control.decision",
    "service.runtime",
    "service.api.app",
    "service.cli.serve",
)


def _imported_after(modules: list[str], depth: int = 1) -> set[str]:
    code = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return {".".join(name.split(".")[:depth]) for name in json.loads(out.stdout)}


def test_models_never_import_the_service_layer() -> None:
    names = [f"models.{m.name}" for m in pkgutil.walk_packages(models.__path__) if not m.ispkg]
    names += ["models.control.solvers"]
    loaded = _imported_after(names)
    assert not loaded & set(FORBIDDEN_IN_MODELS), loaded & set(FORBIDDEN_IN_MODELS)


def test_prediction_and_optimisation_do_not_import_torch() -> None:
    assert "torch" not in _imported_after(list(CONTROLLER_PATH))


def test_the_live_room_device_does_not_import_the_data_generator() -> None:
    loaded = _imported_after(["service.simroom.device"], depth=3)
    assert "models.room.simdata" not in loaded
    assert "models.room.disturbances" in loaded


def _modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted name -> file of every module below ``packages`` (a package is its __init__)."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def _targets(name: str, path: Path, node: ast.Import | ast.ImportFrom,
             modules: dict[str, Path]) -> list[str]:
    """The dotted names an import statement of module ``name`` loads: ``from pkg import x`` is
    the module pkg.x where there is one, else pkg; a relative import is resolved first."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        anchor = package[: len(package) - node.level + 1]
        base = ".".join([*anchor, *([base] if base else [])])
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]


def import_graph(root: Path, packages: tuple[str, ...]) -> dict[str, set[str]]:
    """Module -> the modules of the same trees it imports anywhere in its code (in functions and
    under TYPE_CHECKING too); an import names the longest known module its name starts with."""
    modules = _modules(root, packages)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            for target in _targets(name, path, node, modules):
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    deps.add(target)
        graph[name] = deps
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    try:
        tuple(TopologicalSorter(graph).static_order())
    except CycleError as exc:
        return list(exc.args[1])
    return None


def test_the_import_graph_has_no_cycles() -> None:
    graph = import_graph(ROOT, PACKAGES)
    assert "models.icnn.torch_leak" in graph["models.icnn.torch_factory"]
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_import_graph_sees_imports_in_functions_and_relative_ones(tmp_path: Path) -> None:
    (tmp_path / "pkg" / "sub").mkdir(parents=True)
    (tmp_path / "pkg" / "__init__.py").write_text("from .sub import b\n")
    (tmp_path / "pkg" / "sub" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "a.py").write_text("def f():\n    from pkg.sub import b\n")
    (tmp_path / "pkg" / "sub" / "b.py").write_text("from .. import a\nimport pkg.sub\n")
    graph = import_graph(tmp_path, ("pkg",))
    assert graph == {"pkg": {"pkg.sub.b"}, "pkg.sub": set(), "pkg.a": {"pkg.sub.b"},
                     "pkg.sub.b": {"pkg.a", "pkg.sub"}}
    assert set(_cycle(graph) or []) == {"pkg.a", "pkg.sub.b"}
    (tmp_path / "pkg" / "a.py").write_text("")
    assert _cycle(import_graph(tmp_path, ("pkg",))) is None
