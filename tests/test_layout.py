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
