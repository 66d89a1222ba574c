"""A corrupt or mismatched model artifact or configuration file: ``serve`` as a process says what is
wrong in one line and exits with status 2, never a traceback. The same artifact swapped under a
running ``serve`` (POST /reload, SIGHUP) is checked before it is used: the loaded model stays,
the error shows in /status, the MPC keeps deciding."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest

from conftest import Broker
from live_site import live_site
from service_harness import REPO, TOKEN, free_port, wait_for, write_config

pytestmark = pytest.mark.slow  # a real serve or many generated files: 10-60 s


def _edit(doc: dict[str, Any], change: str) -> dict[str, Any]:
    doc = json.loads(json.dumps(doc))
    if change == "schema":
        doc["features"]["names"][0] = "solar_now"
    elif change == "variant":
        doc["variant"] = "amos"
    elif change == "negative_weight":
        doc["weights"]["wz"][1][0][0] = -0.5
    elif change == "version":
        doc["format_version"] = 99
    return doc


def _bad_models(tmp: Path, model_pair: list[Path]) -> dict[str, tuple[list[Path], str]]:
    """name -> (the room's model files, what the one line must say)."""
    m20, m180 = model_pair
    good = json.loads(m20.read_text())
    cases: dict[str, tuple[list[Path], str]] = {}
    for change, says in (("schema", "feature schema key 'names'"),
                         ("variant", "not convex along rollouts"),
                         ("negative_weight", "negative"), ("version", "format_version 99")):
        path = tmp / f"{change}.json"
        path.write_text(json.dumps(_edit(good, change)))
        cases[change] = ([path, m180], says)
    truncated = tmp / "truncated.json"
    truncated.write_text(m20.read_text()[:5000])
    cases["truncated"] = ([truncated, m180], "not valid JSON")
    deep = tmp / "deep.json"
    deep.write_text("[" * 100_000)
    cases["deep"] = ([deep, m180], "not valid JSON")
    binary = tmp / "binary.json"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    cases["binary"] = ([binary, m180], "not a UTF-8 text file")
    cases["missing"] = ([tmp / "absent.json", m180], "cannot read")
    cases["dev_zero"] = ([Path("/dev/zero"), m180], "not a regular file")
    cases["two_20_minute_models"] = ([m20, m20], "two models with a 20-minute step")
    return cases


def _serve_once(config: Path,
                env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service.cli", "serve", "--config", str(config)],
                          cwd=REPO, capture_output=True, text=True, timeout=60,
                          env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO), **(env or {})})


def _config(tmp: Path, name: str, models: list[Path]) -> Path:
    return write_config(tmp / f"{name}.toml", broker_port=1, api_port=free_port(),
                        store=tmp / f"{name}.sqlite",
                        rooms=[{"name": "r", "models": [str(p) for p in models]}])


def _assert_one_line(result: subprocess.CompletedProcess[str], says: str) -> None:
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith("icnn-mpc serve: error: "), result.stderr
    assert says in errors[0], errors[0]


def test_bad_artifacts_and_configurations_stop_serve_in_one_line(model_pair: list[Path],
                                                                 tmp_path: Path) -> None:
    runs: list[tuple[Path, dict[str, str] | None, str]] = []
    for name, (models, says) in _bad_models(tmp_path, model_pair).items():
        runs.append((_config(tmp_path, name, models), None, says))
    good = _config(tmp_path, "good", model_pair).read_text()
    for name, text, says in [
        ("not_utf8", b"\xff\xfe".decode("latin-1") + good, "cannot read"),
        ("not_toml", good.replace("[[rooms]]", "[[rooms]"), "not valid TOML"),
        ("secret", "api_token = \"0123456789abcdef0123\"\n" + good, "secrets come from the"),
        ("nan", good + "max_heat_kwh = nan\n", "max_heat_kwh"),
        ("no_rooms", good.split("[[rooms]]")[0], "names no room"),
    ]:
        path = tmp_path / f"{name}.toml"
        path.write_bytes(text.encode("latin-1") if name == "not_utf8" else text.encode())
        runs.append((path, None, says))
    runs.append((_config(tmp_path, "short_token", model_pair), {"ICNN_MPC_API_TOKEN": "short"},
                 "api_token"))
    # two at a time: the start-up is mostly imports
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda run: _serve_once(run[0], run[1]), runs))
    for result, (_, _, says) in zip(results, runs, strict=True):
        _assert_one_line(result, says)


# -- the same artifact swapped while running ------------------------------------------------------

SPEED = 600.0
BASE = "icnn-mpc/reload/r"


def test_a_swapped_artifact_is_checked_before_it_is_used(
        mosquitto_broker: Broker, model_pair: list[Path], tmp_path: Path) -> None:
    m20, m180 = (tmp_path / "m20.json", tmp_path / "m180.json")
    shutil.copy(model_pair[0], m20)
    shutil.copy(model_pair[1], m180)
    good_text = m20.read_text()
    with live_site(mosquitto_broker, tmp_path, name="reload", start="2021-07-05T10:00:00Z",
                   speed=SPEED, models=[m20, m180], bases={"r": BASE}) as site:
        clock, recorder = site.clock, site.recorder
        serve = site.serve(site.config())

        def mpc_after(sim_s: float) -> bool:
            return any(c["mode"] == "mpc" and c["ts"] > _iso(sim_s) for c in recorder.commands())

        serve.wait_healthy()
        wait_for(lambda: mpc_after(clock.start_s), 20, "the MPC")
        assert serve.http.post("/reload").status_code == 401
        # a truncated file, by the API
        m20.write_text(good_text[:4000])
        r = serve.http.post("/reload", headers=serve.auth())
        assert r.status_code == 200
        assert r.json()["rooms"]["r"].startswith("kept the loaded model: room r: model ")
        assert "not valid JSON" in r.json()["rooms"]["r"]
        assert "not valid JSON" in serve.http.get("/status").json()["reload_error"]
        swapped = clock.now_s()
        wait_for(lambda: mpc_after(swapped), 2 * 1200 / SPEED + 5, "the MPC with the old model")
        # a model of the wrong variant, by SIGHUP
        doc = json.loads(good_text)
        doc["variant"] = "amos"
        m20.write_text(json.dumps(doc))
        serve.proc.send_signal(signal.SIGHUP)
        wait_for(lambda: "not convex along rollouts" in str(
                 serve.http.get("/status").json()["reload_error"]),
                 5, "the refused reload")
        swapped = clock.now_s()
        wait_for(lambda: mpc_after(swapped), 2 * 1200 / SPEED + 5, "the MPC with the old model")
        assert serve.status("r")["model_loaded"] is True
        # the good file again
        m20.write_text(good_text)
        r = serve.http.post("/reload", headers=serve.auth())
        assert r.json()["rooms"]["r"] == "reloaded"
        assert serve.http.get("/status").json()["reload_error"] is None
    code = serve.stop()  # stopped at the site's end: its exit status
    assert code == 0
    log = serve.output()
    assert "Traceback" not in log and TOKEN not in log
    assert log.count("reload: room r: model") == 2  # each refusal logged once, in one line


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))
