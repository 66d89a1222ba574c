"""No error, log line or traceback holds a secret: every class of settings error, with the API
token and the broker password both set, in process and through ``icnn-mpc serve``."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from models.errors import ConfigError
from service.config import load_settings
from service.redact import RedactingFilter, redact, secrets_from_environment

REPO = Path(__file__).resolve().parents[1]
TOKEN = "7d3f1c9a0b8e4f2a6c5d7e9f1a3b5c7d"
PASSWORD = "broker-Pw-93ac1f0e"
GOOD = """
site = "nest"
[mqtt]
host = "127.0.0.1"
port = 1
username = "controller"
[api]
port = 0
[[rooms]]
name = "bedroom-1"
"""

#: (name, TOML text, extra environment): each a different path to a settings error
CASES: list[tuple[str, str, dict[str, str]]] = [
    ("timezone in the file", GOOD.replace('site = "nest"', 'site = "nest"\ntimezone = "Mars/X"'),
     {}),
    ("timezone in the environment", GOOD, {"ICNN_MPC_TIMEZONE": "Nowhere/X"}),
    ("duplicate room", GOOD + '[[rooms]]\nname = "bedroom-1"\n', {}),
    ("band lower above upper", GOOD + "[rooms.comfort]\nlower_c = 26.0\n", {}),
    ("shared base topic", GOOD + '[[rooms]]\nname = "b2"\nbase = "icnn-mpc/nest/bedroom-1"\n',
     {}),
    ("unknown key", GOOD + "colour = 1\n", {}),
    ("unknown room key", GOOD + "flavour = 2\n", {}),
    ("type in the environment", GOOD, {"ICNN_MPC_API__PORT": "eighty"}),
    ("nested JSON in the environment", GOOD, {"ICNN_MPC_MQTT": "{not json"}),
    ("password nested in the environment", GOOD,
     {"ICNN_MPC_MQTT__PASSWORD": PASSWORD + "-nested"}),
    ("token nested in the environment", GOOD, {"ICNN_MPC_API__TOKEN": TOKEN + "-nested"}),
    ("placeholder rooms list", GOOD.replace('name = "bedroom-1"', 'name = "bed room"'), {}),
    ("bad steps", GOOD + 'steps = "20:x"\n', {}),
    ("not TOML", "site = [", {}),
    ("a secret in the file", GOOD + f'api_token = "{TOKEN}"\n', {}),
    ("huge value", GOOD.replace('site = "nest"', f'site = "{"n" * 5000}{TOKEN}"'), {}),
]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in list(os.environ):
        if key.startswith("ICNN_MPC_"):
            monkeypatch.delenv(key)


def _secret_env(tmp_path: Path, how: str) -> dict[str, str]:
    if how == "variables":
        return {"ICNN_MPC_API_TOKEN": TOKEN, "ICNN_MPC_MQTT_PASSWORD": PASSWORD}
    (tmp_path / "token").write_text(TOKEN + "\n")
    (tmp_path / "password").write_text(PASSWORD + "\n")
    return {"ICNN_MPC_API_TOKEN_FILE": str(tmp_path / "token"),
            "ICNN_MPC_MQTT_PASSWORD_FILE": str(tmp_path / "password")}


def _assert_clean(text: str) -> None:
    assert TOKEN not in text and PASSWORD not in text, text
    # nor a recognisable part of one
    assert TOKEN[:12] not in text and PASSWORD[:10] not in text, text


@pytest.mark.parametrize("how", ["variables", "files"])
@pytest.mark.parametrize(("name", "text", "env"), CASES, ids=[c[0] for c in CASES])
def test_no_settings_error_holds_a_secret(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          how: str, name: str, text: str,
                                          env: dict[str, str]) -> None:
    for key, value in {**_secret_env(tmp_path, how), **env}.items():
        monkeypatch.setenv(key, value)
    config = tmp_path / "c.toml"
    config.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_settings(config)
    message = str(info.value)
    assert "\n" not in message and message.startswith("config")
    _assert_clean(message)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "text", "env"), [CASES[0], CASES[1], CASES[3], CASES[7],
                                                   CASES[9]],
                         ids=[CASES[i][0] for i in (0, 1, 3, 7, 9)])
def test_serve_prints_no_secret_on_a_settings_error(tmp_path: Path, name: str, text: str,
                                                    env: dict[str, str]) -> None:
    config = tmp_path / "c.toml"
    config.write_text(text)
    result = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--config", str(config)], cwd=REPO,
        capture_output=True, text=True, timeout=60,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO),
             **_secret_env(tmp_path, "variables"), **env})
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert "icnn-mpc serve: error: config" in result.stderr
    _assert_clean(result.stdout + result.stderr)


def test_log_records_and_tracebacks_are_redacted() -> None:
    secrets = secrets_from_environment({"ICNN_MPC_API_TOKEN": TOKEN,
                                        "ICNN_MPC_MQTT_PASSWORD": PASSWORD, "HOME": "/root"})
    assert secrets == {TOKEN, PASSWORD}
    record = logging.LogRecord("x", logging.ERROR, __file__, 1, "connect %s as %r", (
        "broker", {"password": PASSWORD}), None)
    try:
        raise RuntimeError(f"bad token {TOKEN}")
    except RuntimeError:
        record.exc_info = sys.exc_info()
    assert RedactingFilter(secrets).filter(record)
    text = logging.Formatter().format(record)
    _assert_clean(text)
    assert "connect broker as {'password': '***'}" in text and "bad token ***" in text
    assert redact("a" + TOKEN + "b", secrets) == "a***b"


def test_an_unbounded_secret_file_is_refused(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    config = tmp_path / "c.toml"
    config.write_text(GOOD)
    monkeypatch.setenv("ICNN_MPC_API_TOKEN_FILE", "/dev/zero")
    with pytest.raises(ConfigError, match="cannot read /dev/zero: FileTooLarge"):
        load_settings(config)
    monkeypatch.delenv("ICNN_MPC_API_TOKEN_FILE")
    with pytest.raises(ConfigError, match="cannot read: FileTooLarge"):
        load_settings("/dev/zero")
