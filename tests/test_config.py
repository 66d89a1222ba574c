"""Settings: TOML plus environment, secrets only from the environment, one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from models.errors import ConfigError
from service.config import RoomSettings, load_settings

GOOD = """
site = "nest"
[mqtt]
host = "broker.local"
port = 1883
username = "controller"
[api]
port = 8081
[store]
path = "/tmp/x.sqlite"
[[rooms]]
name = "bedroom-1"
max_heat_kwh = 0.3
[rooms.comfort]
lower_c = 21.5
"""


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for key in list(os.environ):
        if key.startswith("ICNN_MPC_"):
            monkeypatch.delenv(key)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "controller.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_the_file_is_read_and_the_environment_wins(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ICNN_MPC_MQTT__HOST", "mosquitto")
    monkeypatch.setenv("ICNN_MPC_API__PORT", "9000")
    s = load_settings(_write(tmp_path, GOOD))
    assert (s.site, s.mqtt.host, s.mqtt.port, s.mqtt.username) == ("nest", "mosquitto", 1883,
                                                                   "controller")
    assert s.api.port == 9000
    room = s.rooms[0]
    assert room.topics(s.site).base == "icnn-mpc/nest/bedroom-1"
    assert room.comfort_band(s.timezone).lower_c == 21.5
    assert room.max_age_of("room_temperature") is None  # learned from the traffic
    assert RoomSettings(name="r", sensor_interval_s=300).max_age_of("room_temperature") == 600.0
    assert s.availability_topic == "icnn-mpc/nest/controller/availability"
    assert s.token() is None


def test_secrets_come_from_the_environment_or_a_file(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "token"
    secret.write_text("0123456789abcdef0123\n", encoding="utf-8")
    monkeypatch.setenv("ICNN_MPC_API_TOKEN_FILE", str(secret))
    monkeypatch.setenv("ICNN_MPC_MQTT_PASSWORD", "broker-secret")
    s = load_settings(_write(tmp_path, GOOD))
    assert s.token() == "0123456789abcdef0123"
    assert s.broker_password() == "broker-secret"
    assert "broker-secret" not in repr(s) and "0123456789abcdef" not in repr(s)


@pytest.mark.parametrize(("text", "message"), [
    (GOOD + '\napi_token = "0123456789abcdef0123"\n', "api_token: secrets come from the env"),
    (GOOD.replace('username = "controller"', 'username = "c"\npassword = "p"'),
     "mqtt.password: secrets come from the environment"),
    (GOOD.replace("max_heat_kwh = 0.3", "max_heat_kwh = -1"),
     "rooms.0.max_heat_kwh: Input should be greater than 0"),
    (GOOD.replace("port = 1883", "port = 99999"), "mqtt.port: Input should be less than"),
    (GOOD.replace("[api]", "[api]\nprot = 1"), "api.prot: Extra inputs are not permitted"),
    (GOOD + '[[rooms]]\nname = "bedroom-1"\n', "duplicate room names ['bedroom-1']"),
    (GOOD.replace('name = "bedroom-1"', 'name = "bed room"'), "rooms.0.name: String should"),
    (GOOD.replace('site = "nest"', 'site = "nest"\ntimezone = "Mars/Olympus"'),
     "unknown timezone 'Mars/Olympus'"),
    (GOOD.replace("max_heat_kwh = 0.3", 'max_heat_kwh = 0.3\nsteps = "20:x"'),
     "steps: expected e.g. '20:3,180:2'"),
    ("site = [", "not valid TOML"),
    (GOOD.replace("max_heat_kwh = 0.3", "max_heat_kwh = 0.3\ninput_weight = inf"),
     "rooms.0.input_weight: Input should be a finite number"),
    (GOOD.replace("max_heat_kwh = 0.3", "max_heat_kwh = 0.3\nslack_weight = nan"),
     "rooms.0.slack_weight: Input should be a finite number"),
    (GOOD.replace("max_heat_kwh = 0.3", "max_heat_kwh = 0.3\ninput_weight = 1e300"),
     "rooms.0.input_weight: Input should be less than or equal to 1000000"),
    (GOOD.replace("lower_c = 21.5", "lower_c = -inf"),
     "rooms.0.comfort.lower_c: Input should be a finite number"),
])
def test_a_wrong_setting_is_one_line_naming_it(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_settings(_write(tmp_path, text))
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_placeholder_tokens_and_bad_environment_are_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _write(tmp_path, GOOD)
    for token in ("changeme", "tiny-7c1"):
        monkeypatch.setenv("ICNN_MPC_API_TOKEN", token)
        with pytest.raises(ConfigError, match="placeholder or shorter") as info:
            load_settings(path)
        assert token not in str(info.value)
    monkeypatch.delenv("ICNN_MPC_API_TOKEN")
    monkeypatch.setenv("ICNN_MPC_API__PORT", "eighty")
    with pytest.raises(ConfigError, match=r"api\.port"):
        load_settings(path)


def test_missing_and_binary_files_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_settings(tmp_path / "absent.toml")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="cannot read: UnicodeDecodeError"):
        load_settings(binary)


def test_the_deploy_example_is_a_valid_configuration() -> None:
    example = Path(__file__).resolve().parents[1] / "deploy" / "controller.example.toml"
    settings = load_settings(example)
    assert settings.rooms and settings.rooms[0].models == []
    assert settings.store.path == Path("/var/lib/icnn-mpc/store.sqlite")


def test_the_deploy_example_documents_every_key() -> None:
    """Every setting of the file (every field of every section, secrets aside) appears in
    deploy/controller.example.toml, set or commented out, under its own section."""
    import re

    from pydantic import BaseModel

    from service.config import Settings

    text = (Path(__file__).resolve().parents[1] / "deploy" / "controller.example.toml"
            ).read_text(encoding="utf-8")
    sections: dict[str, str] = {}
    current = ""
    for line in text.splitlines():
        header = re.match(r"^\[\[?([a-z.]+)\]\]?", line)
        if header:
            current = header.group(1)
        sections[current] = sections.get(current, "") + line + "\n"

    def keys(model: type[BaseModel], where: str) -> list[tuple[str, str]]:
        out = []
        for name, field in model.model_fields.items():
            kind = field.annotation
            if name.startswith(("api_token", "mqtt_password")):
                continue
            inner = [a for a in getattr(kind, "__args__", ()) if isinstance(a, type)]
            nested = kind if isinstance(kind, type) and issubclass(kind, BaseModel) else next(
                (a for a in inner if issubclass(a, BaseModel)), None)
            if nested is not None:
                out += keys(nested, f"{where}.{name}".lstrip("."))
            else:
                out.append((where, name))
        return out

    missing = [f"[{where}] {name}" for where, name in keys(Settings, "")
               if not re.search(rf"^#? ?{name} =", sections.get(where, ""), re.M)]
    assert not missing, missing
