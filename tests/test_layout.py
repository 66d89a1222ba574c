"""The layout rules: models/ never reaches the world; the controller's path needs no torch."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys

import models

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
    "models.network",
    "models.features",
    "models.rollout",
    "models.mpc",
    "models.solvers",
    "models.artifact",
    "models.comfort",
)


def _imported_after(modules: list[str]) -> set[str]:
    code = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return {name.split(".")[0] for name in json.loads(out.stdout)}


def test_models_never_import_the_service_layer() -> None:
    names = [f"models.{m.name}" for m in pkgutil.walk_packages(models.__path__) if not m.ispkg]
    names += ["models.solvers"]
    loaded = _imported_after(names)
    assert not loaded & set(FORBIDDEN_IN_MODELS), loaded & set(FORBIDDEN_IN_MODELS)


def test_prediction_and_optimisation_do_not_import_torch() -> None:
    assert "torch" not in _imported_after(list(CONTROLLER_PATH))
