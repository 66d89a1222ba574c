"""`icnn-mpc serve` never imports torch (nor matplotlib): the serving image has neither.

A fresh interpreter, in which importing torch or matplotlib fails outright, builds what
``serve`` builds, for a site of three rooms, one with a PICNN pair, one with an ARX model and
one that commissions itself (its lifecycle, registry and training jobs):
the settings from a TOML file, model artifacts loaded and checked, the runtime, the API app,
one control cycle and the API's answers, then asserts that neither module was imported. The
artifacts are written here, in this process (which may have torch), from seeded random
networks and a fitted ARX model.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from models.icnn.artifact import save

from mpc_cases import random_pair_files

REPO = Path(__file__).resolve().parents[1]

_CHILD = textwrap.dedent(
    """
    import importlib.abc
    import sys

    class Refuse(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("torch", "matplotlib"):
                raise ImportError(f"serve imported {name}")
            return None

    sys.meta_path.insert(0, Refuse())

    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.cli import build_parser
    from service.cli.serve import run  # noqa: F401  (the sub-command's own module)
    from service.cli.commission import run as commission  # noqa: F401  (the training job's)
    from service.cli.models import run as models  # noqa: F401
    from service.clock import SimClock
    from service.config import load_settings
    from service.runtime import Runtime

    build_parser("serve").parse_args(["serve", "--config", sys.argv[1]])
    settings = load_settings(sys.argv[1])
    clock = SimClock(1625140800.0, 1.0, 0.0, wall_time=lambda: 0.0)
    runtime = Runtime.create(settings, clock, connect=False)
    assert runtime.rooms["picnn"].model is not None and runtime.rooms["arx"].model is not None
    assert runtime.rooms["new"].commissioning is not None and runtime.training is not None
    runtime.run_cycle(1625140800, 1625140800.0)
    runtime.run_minute(1625140860, 1625140860.0)
    app = create_app(runtime)
    with TestClient(app) as client:
        for path in ("/health", "/status", "/metrics"):
            assert client.get(path).status_code == 200, path
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "matplotlib"))
    assert not loaded, loaded
    print("serve: no torch, no matplotlib;", len(sys.modules), "modules")
    """
)


def _armax(path: Path) -> Path:
    """A stable 20-minute ARX model (the artifact `train --arch armax` writes)."""
    from models.icnn import armax

    terms = dict.fromkeys(armax.TERMS, 0.0)
    terms.update(ambient=0.05, neighbor=0.05, heat_energy=2.0, solar_k=0.001)
    return save(path, armax.from_terms(20, terms))


@pytest.mark.slow  # a Python child
def test_serve_builds_its_site_without_torch(tmp_path: Path) -> None:
    models = random_pair_files(tmp_path)
    config = tmp_path / "controller.toml"
    config.write_text(textwrap.dedent(f"""
        site = "t"
        [mqtt]
        host = "127.0.0.1"
        port = 1
        [api]
        host = "127.0.0.1"
        port = 0
        [store]
        path = "{tmp_path / 'store.sqlite'}"
        [[rooms]]
        name = "picnn"
        models = ["{models[0]}", "{models[1]}"]
        max_heat_kwh = 0.2
        [[rooms]]
        name = "arx"
        models = ["{_armax(tmp_path / 'arx20.json')}"]
        max_heat_kwh = 0.2
        [[rooms]]
        name = "new"
        """), encoding="utf-8")
    done = subprocess.run([sys.executable, "-c", _CHILD, str(config)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-4000:]
    assert "serve: no torch, no matplotlib" in done.stdout


_NO_TORCH_CLI = textwrap.dedent(
    """
    import contextlib
    import importlib.abc
    import io
    import sys

    class Missing(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            top = name.split(".")[0]
            if top in ("torch", "matplotlib"):
                raise ModuleNotFoundError(f"No module named {top!r}", name=top)
            return None

    sys.meta_path.insert(0, Missing())
    from service.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["train", "--data", "x.csv", "--arch", "picnn", "--out", "m.json"])
    assert code == 2, code
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err.getvalue(), err.getvalue()
    assert lines[0].startswith("icnn-mpc train: error: needs torch"), lines[0]
    assert "pip install '.[train]'" in lines[0] and "trainer" in lines[0]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        main(["--help"])
    assert "serve" in out.getvalue() and "needs torch" in out.getvalue(), out.getvalue()
    print("ok")
    """
)


@pytest.mark.slow  # a Python child
def test_a_training_command_without_torch_says_what_to_install() -> None:
    """In an install without torch (the serving image) ``icnn-mpc train`` is one line naming
    the training extra and the trainer service, and ``icnn-mpc --help`` still lists every
    command."""
    result = subprocess.run([sys.executable, "-c", _NO_TORCH_CLI], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip().endswith("ok")
