"""The container image and the compose file, checked without a Docker engine.

Both files are parsed (the Dockerfile by instruction, the compose file as YAML with its
variables resolved to their defaults) and held against what they refer to: the install script,
the files they copy and mount, the controller's example configuration, the broker's ACL and
configuration, the secrets that deploy/make-secrets.sh makes, .env.example and
deploy/README.md. Where something can be run (the health check, the helper scripts), it is.
"""

from __future__ import annotations

import http.server
import json
import os
import re
import shlex
import socket
import stat
import subprocess
import sys
import threading
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import pytest
import yaml

from service.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
MOSQUITTO = DEPLOY / "mosquitto"
CONFIG_IN_IMAGE = "/etc/icnn-mpc/controller.toml"
DATA_DIR = "/var/lib/icnn-mpc"


# -- reading the files -------------------------------------------------------------------------


@dataclass(frozen=True)
class Instruction:
    keyword: str  # upper case
    args: str

    def exec_form(self) -> list[str] | None:
        """The JSON array of an exec-form argument (CMD ["a", "b"]), or None."""
        text = self.args.strip()
        if not text.startswith("["):
            return None
        value = json.loads(text)
        assert isinstance(value, list) and all(isinstance(v, str) for v in value), text
        return value


def dockerfile() -> list[Instruction]:
    """The Dockerfile's instructions: comments dropped, continuation lines joined."""
    instructions: list[Instruction] = []
    pending = ""
    for raw in (REPO / "Dockerfile").read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):
            continue  # a comment inside a continued instruction
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        text = pending + line
        pending = ""
        keyword, _, args = text.partition(" ")
        instructions.append(Instruction(keyword.upper(), args.strip()))
    assert not pending, "the Dockerfile ends inside a continued line"
    return instructions


def only(instructions: list[Instruction], keyword: str) -> list[Instruction]:
    return [i for i in instructions if i.keyword == keyword]


_VARIABLE = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<op>:?[-?+])?(?P<arg>[^}]*)\}")


def compose_text(name: str = "docker-compose.yml") -> str:
    return (REPO / name).read_text(encoding="utf-8")


def with_defaults(value: Any) -> Any:
    """A compose value with every ${VAR:-default} replaced by its default (what compose uses
    with nothing in .env), ${VAR:?message} by "<required VAR>"."""
    if isinstance(value, str):
        def resolve(match: re.Match[str]) -> str:
            op = match["op"] or ""
            if op.endswith("?"):
                return f"<required {match['name']}>"
            return match["arg"] if op.endswith("-") else ""
        return _VARIABLE.sub(resolve, value)
    if isinstance(value, list):
        return [with_defaults(v) for v in value]
    if isinstance(value, dict):
        return {k: with_defaults(v) for k, v in value.items()}
    return value


def compose(name: str = "docker-compose.yml") -> dict[str, Any]:
    loaded = yaml.safe_load(compose_text(name))
    assert isinstance(loaded, dict)
    return with_defaults(loaded)  # type: ignore[no-any-return]


def variables(text: str) -> set[str]:
    """The variables a compose file reads (comment lines left out)."""
    code = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    return {m["name"] for m in _VARIABLE.finditer(code)}


def env_example() -> dict[str, str]:
    entries: dict[str, str] = {}
    for line in (REPO / ".env.example").read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.startswith("#"):
            key, sep, value = line.partition("=")
            assert sep and re.fullmatch(r"[A-Z][A-Z0-9_]*", key), line
            entries[key] = value
    return entries


def example_config() -> dict[str, Any]:
    with (DEPLOY / "controller.example.toml").open("rb") as f:
        return tomllib.load(f)


def acl_rights() -> dict[str, list[tuple[str, str]]]:
    """user -> [(access, topic pattern)] of deploy/mosquitto/acl."""
    rights: dict[str, list[tuple[str, str]]] = {}
    user = None
    for line in (MOSQUITTO / "acl").read_text(encoding="utf-8").splitlines():
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if words[0] == "user":
            user = words[1]
            rights[user] = []
        else:
            assert words[0] == "topic" and user is not None, line
            rights[user].append((words[1], words[2]))
    return rights


def mosquitto_settings() -> dict[str, list[str]]:
    settings: dict[str, list[str]] = {}
    for line in (MOSQUITTO / "mosquitto.conf").read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.startswith("#"):
            key, _, value = line.strip().partition(" ")
            settings.setdefault(key, []).append(value)
    return settings


def option(command: list[str], name: str) -> str:
    index = command.index(name)
    return command[index + 1]


def dockerignore_includes(path: str) -> bool:
    """Whether .dockerignore leaves ``path`` in the build context.

    Docker's rules for the patterns used here: in order, the last pattern that matches the path
    or one of its parent directories wins; "!" re-includes; "*" does not cross "/", "**" does.
    """
    included = True
    for raw in (REPO / ".dockerignore").read_text(encoding="utf-8").splitlines():
        pattern = raw.strip()
        if not pattern or pattern.startswith("#"):
            continue
        negate = pattern.startswith("!")
        pattern = pattern.removeprefix("!").strip("/")
        regex = re.escape(pattern).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*")
        regex = regex.replace(r"\*", "[^/]*").replace(r"\?", "[^/]")
        parts = path.split("/")
        prefixes = ["/".join(parts[:n]) for n in range(1, len(parts) + 1)]
        if any(re.fullmatch(regex, p) for p in prefixes):
            included = negate
    return included


# -- the image ----------------------------------------------------------------------------------


def test_the_image_installs_with_setup_sh_like_the_readme() -> None:
    instructions = dockerfile()
    assert instructions[0] == Instruction("FROM", "python:3.11-slim")
    assert len(only(instructions, "FROM")) == 1
    runs = only(instructions, "RUN")
    installs = [r for r in runs if "deploy/setup.sh" in r.args]
    assert len(installs) == 1, "one install step"
    words = shlex.split(installs[0].args.split("&&")[0])
    assert words == ["deploy/setup.sh", "--no-broker"]  # no broker, no test tools
    assert not any(re.search(r"\bpip3? install\b|-m pip\b", r.args) for r in runs), \
        "packages are installed by deploy/setup.sh only"
    # setup.sh installs the pinned versions; the files it needs are copied before it runs
    setup = (DEPLOY / "setup.sh").read_text(encoding="utf-8")
    assert re.search(r"pip install .*-c constraints\.txt", setup)
    copied_before = {src for i in instructions[: instructions.index(installs[0])]
                     if i.keyword == "COPY" for src in shlex.split(i.args)[:-1]}
    assert {"pyproject.toml", "constraints.txt", "README.md", "deploy/setup.sh", "models",
            "service"} <= copied_before
    # the README's commands and the CI run the same script
    assert "deploy/setup.sh" in (REPO / "README.md").read_text(encoding="utf-8")
    makefile = (REPO / "Makefile").read_text(encoding="utf-8")
    assert re.search(r"^test:.*\n\tdeploy/setup\.sh --dev$", makefile, re.MULTILINE)
    assert "make test" in (REPO / ".ci" / "run").read_text(encoding="utf-8")


def test_setup_sh_knows_every_option_it_is_given() -> None:
    usage = subprocess.run(["bash", str(DEPLOY / "setup.sh"), "--help"], capture_output=True,
                           text=True, check=True).stdout
    known = set(re.findall(r"--[a-z-]+", usage)) - {"--help"}
    assert known == {"--dev", "--no-broker"}
    given: set[str] = set()
    for name in ("Dockerfile", "Makefile", "README.md", "deploy/README.md"):
        text = (REPO / name).read_text(encoding="utf-8")
        for call in re.findall(r"deploy/setup\.sh((?: --[a-z-]+)*)", text):
            given |= set(call.split())
    assert given and given <= known, given - known
    refused = subprocess.run(["bash", str(DEPLOY / "setup.sh"), "--no-such-option"],
                             capture_output=True, text=True)
    assert refused.returncode == 2 and "unknown option '--no-such-option'" in refused.stderr


def test_the_image_takes_cpu_torch_at_the_pinned_version() -> None:
    instructions = dockerfile()
    args = {i.args.partition("=")[0]: i.args.partition("=")[2] for i in only(instructions, "ARG")}
    assert args.get("PIP_EXTRA_INDEX_URL") == "https://download.pytorch.org/whl/cpu"
    constraints = (REPO / "constraints.txt").read_text(encoding="utf-8")
    assert re.search(r"^torch==\d+\.\d+\.\d+$", constraints, re.MULTILINE)
    # and the build fails where a CUDA build came in all the same
    install = next(r for r in only(instructions, "RUN") if "deploy/setup.sh" in r.args)
    assert "torch.version.cuda is not None" in install.args


def test_every_copied_file_exists_and_is_in_the_build_context() -> None:
    copies = only(dockerfile(), "COPY")
    assert copies
    for copy in copies:
        words = shlex.split(copy.args)
        assert not any(w.startswith("--from") for w in words)
        for source in words[:-1]:
            assert (REPO / source).exists(), source
            assert dockerignore_includes(source), f".dockerignore leaves out {source}"
    for kept_out in ("secrets/api_token", ".env", ".venv/bin/python", "out/quickstart/m20.json",
                     ".git/config", "tests/test_deploy.py", "service/__pycache__/x.pyc"):
        assert not dockerignore_includes(kept_out), kept_out
    assert dockerignore_includes("service/simroom/device.py")


def test_the_image_runs_as_its_own_user_and_holds_no_secret() -> None:
    instructions = dockerfile()
    users = only(instructions, "USER")
    assert users, "no USER: the container would run as root"
    uid, _, gid = users[-1].args.partition(":")
    assert uid not in ("0", "root") and gid not in ("0", "root")
    assert instructions.index(users[-1]) > max(instructions.index(r)
                                               for r in only(instructions, "RUN"))
    created = " ".join(r.args for r in only(instructions, "RUN"))
    assert f"useradd --system --uid {uid}" in created
    assert re.search(rf"chown -R {uid}:{gid or uid} {DATA_DIR}\b", created)
    for instruction in only(instructions, "ENV") + only(instructions, "ARG"):
        assert not re.search(r"PASSWORD|TOKEN|SECRET|_KEY\b", instruction.args), instruction
    for copy in only(instructions, "COPY"):
        assert not re.search(r"secret|\.env\b|passwd", copy.args), copy


def test_the_image_serves_the_example_configuration_on_its_volume() -> None:
    instructions = dockerfile()
    config = example_config()
    copies = {shlex.split(c.args)[-1]: shlex.split(c.args)[0] for c in only(instructions, "COPY")}
    assert copies[CONFIG_IN_IMAGE] == "deploy/controller.example.toml"
    entrypoint = only(instructions, "ENTRYPOINT")[-1].exec_form()
    cmd = only(instructions, "CMD")[-1].exec_form()
    assert entrypoint == ["icnn-mpc"]
    assert cmd == ["serve", "--config", CONFIG_IN_IMAGE]
    assert [v.args for v in only(instructions, "VOLUME")] == [DATA_DIR]
    assert config["store"]["path"].startswith(DATA_DIR + "/")
    assert [v.args for v in only(instructions, "EXPOSE")] == [str(config["api"]["port"])]


def _healthcheck_command() -> list[str]:
    (check,) = only(dockerfile(), "HEALTHCHECK")
    options, _, command = check.args.partition("CMD ")
    assert re.fullmatch(r"(--[a-z-]+=\w+ ?)+", options.strip()), options
    parsed = Instruction("CMD", command).exec_form()
    assert parsed is not None
    return parsed


def test_the_compose_health_check_is_the_images() -> None:
    command = _healthcheck_command()
    assert command[0] == "/opt/icnn-mpc/.venv/bin/python" and command[1] == "-c"
    assert "urllib" in command[2] and "/health" in command[2] and "curl" not in command[2]
    controller = compose()["services"]["controller"]
    assert controller["healthcheck"]["test"] == ["CMD", *command]


class _Health(http.server.BaseHTTPRequestHandler):
    answer: tuple[int, bytes] = (200, b"{}")

    def do_GET(self) -> None:  # the name http.server calls
        status, body = self.answer if self.path == "/health" else (404, b"{}")
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        pass


@pytest.fixture
def health_server() -> Iterator[http.server.HTTPServer]:
    server = http.server.HTTPServer(("127.0.0.1", 0), _Health)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5.0)


def test_the_health_check_passes_only_on_a_healthy_answer(
    health_server: http.server.HTTPServer,
) -> None:
    command = [sys.executable, *_healthcheck_command()[1:]]
    env = {**os.environ, "ICNN_MPC_API__PORT": str(health_server.server_address[1])}

    def check(status: int, body: bytes) -> int:
        _Health.answer = (status, body)
        return subprocess.run(command, env=env, capture_output=True, timeout=20).returncode

    assert check(200, b'{"status": "ok", "rooms": 1}') == 0
    assert check(200, b'{"status": "starting"}') != 0
    assert check(503, b'{"status": "ok"}') != 0
    assert check(200, b"not json") != 0
    with socket.socket() as unused:  # bound, not listening: the connection is refused
        unused.bind(("127.0.0.1", 0))
        closed = {**env, "ICNN_MPC_API__PORT": str(unused.getsockname()[1])}
        assert subprocess.run(command, env=closed, capture_output=True, timeout=20).returncode


# -- the controller's example configuration -----------------------------------------------------


def test_the_example_configuration_has_the_settings_of_the_contract() -> None:
    config = example_config()
    assert set(config) == {"site", "timezone", "site_cycle_budget_s", "mqtt", "api", "store",
                           "rooms"}
    assert re.fullmatch(r"[a-z0-9-]+", config["site"])
    assert 0 < config["site_cycle_budget_s"] <= 1200
    ZoneInfo(config["timezone"])
    mqtt = config["mqtt"]
    assert isinstance(mqtt["host"], str) and isinstance(mqtt["port"], int)
    assert mqtt["tls"] is False and mqtt["username"] in acl_rights()
    assert set(mqtt) <= {"host", "port", "username", "tls", "ca_file", "certfile", "keyfile"}
    assert config["api"] == {"host": "0.0.0.0", "port": 8080}
    assert set(config["store"]) == {"path", "retention_days"}
    assert config["store"]["retention_days"] > 0
    assert config["rooms"], "at least one room"
    for room in config["rooms"]:
        assert {"name", "models", "max_heat_kwh"} <= set(room)
        assert re.fullmatch(r"[a-z0-9-]+", room["name"])
        assert all(m.startswith(DATA_DIR + "/models/") for m in room["models"])
        assert 0 < room["max_heat_kwh"] < 10
    # the commented-out options are the contract's too, and nothing secret is in the file
    text = (DEPLOY / "controller.example.toml").read_text(encoding="utf-8")
    for key in ("ca_file", "certfile", "keyfile", "models"):
        assert re.search(rf"^# {key} = ", text, re.MULTILINE), key
    for key in ("ICNN_MPC_API_TOKEN", "ICNN_MPC_API_TOKEN_FILE", "ICNN_MPC_MQTT_PASSWORD",
                "ICNN_MPC_MQTT_PASSWORD_FILE"):
        assert key in text

    def keys(value: Any) -> Iterator[str]:
        if isinstance(value, dict):
            for k, v in value.items():
                yield k
                yield from keys(v)
        elif isinstance(value, list):
            for v in value:
                yield from keys(v)

    assert not [k for k in keys(config) if re.search("password|token|secret", k)]


# -- the compose file ---------------------------------------------------------------------------

SERVICE_KEYS = {"image", "build", "command", "entrypoint", "environment", "secrets", "volumes",
                "ports", "depends_on", "healthcheck", "restart", "profiles", "user"}


def test_the_compose_file_has_the_three_services_and_only_known_keys() -> None:
    spec = compose()
    assert {k for k in spec if not k.startswith("x-")} == {"name", "services", "volumes",
                                                           "secrets"}
    services = spec["services"]
    assert set(services) == {"mosquitto", "controller", "sim-room"}
    for name, service in services.items():
        assert set(service) <= SERVICE_KEYS, (name, set(service) - SERVICE_KEYS)
    assert "profiles" not in services["mosquitto"] and "profiles" not in services["controller"]
    assert services["sim-room"]["profiles"] == ["sim"]
    assert services["mosquitto"]["image"] == "eclipse-mosquitto:2"
    for name in ("controller", "sim-room"):  # one image, built from the Dockerfile
        assert services[name]["build"] == {"context": ".", "dockerfile": "Dockerfile"}
        assert services[name]["image"] == services["controller"]["image"]
    # no unbraced $VAR, which this test would not resolve
    code = [ln for ln in compose_text().splitlines() if not ln.lstrip().startswith("#")]
    assert not [ln for ln in code if re.search(r"\$(?![{$])", ln)]


def test_the_broker_service_runs_the_deployed_configuration() -> None:
    mosquitto = compose()["services"]["mosquitto"]
    assert "./deploy/mosquitto:/mosquitto/config:ro" in mosquitto["volumes"]
    data = [v for v in mosquitto["volumes"] if v.endswith(":/mosquitto/data")]
    assert len(data) == 1 and data[0].split(":")[0] in compose()["volumes"]
    settings = mosquitto_settings()
    assert settings["allow_anonymous"] == ["false"]
    assert settings["listener"] == ["1883"]
    assert mosquitto["ports"] == ["127.0.0.1:1883:1883"]
    assert settings["persistence_location"] == ["/mosquitto/data/"]
    # every file the container reads from /mosquitto/config is in deploy/mosquitto
    command = mosquitto["command"]
    check = mosquitto["healthcheck"]["test"]
    assert command[0] == "sh" and check[:2] == ["CMD", "sh"]
    texts = [" ".join(command), " ".join(check)]
    for name in ("mosquitto.conf", "entrypoint.sh", "healthcheck.sh"):
        lines = (MOSQUITTO / name).read_text().splitlines()
        texts += [line for line in lines if not line.startswith("#")]
    named = set(re.findall(r"/mosquitto/config/([\w.-]+)", "\n".join(texts)))
    assert {"entrypoint.sh", "healthcheck.sh", "acl", "mosquitto.conf", "make-passwd.sh"} <= named
    for name in named:
        assert (MOSQUITTO / name).is_file(), name
    # the entry point writes the password file where the configuration reads it
    entrypoint = (MOSQUITTO / "entrypoint.sh").read_text()
    (password_file,) = settings["password_file"]
    assert re.search(rf"make-passwd\.sh /run/secrets /mosquitto/config/acl {password_file}$",
                     entrypoint, re.MULTILINE)
    assert f"chown mosquitto:mosquitto {password_file}" in entrypoint
    assert settings["acl_file"] == ["/mosquitto/config/acl"]
    for script in ("entrypoint.sh", "healthcheck.sh", "make-passwd.sh"):
        subprocess.run(["sh", "-n", str(MOSQUITTO / script)], check=True)


def test_the_controller_service() -> None:
    spec = compose()
    controller = spec["services"]["controller"]
    environment = controller["environment"]
    assert controller["command"] == ["serve", "--config", CONFIG_IN_IMAGE]
    assert f"./deploy/controller.example.toml:{CONFIG_IN_IMAGE}:ro" in controller["volumes"]
    data = [v for v in controller["volumes"] if v.endswith(f":{DATA_DIR}")]
    assert len(data) == 1 and data[0].split(":")[0] in spec["volumes"]  # a named volume
    assert environment["ICNN_MPC_MQTT__HOST"] == "mosquitto"
    assert environment["ICNN_MPC_MQTT__PORT"] == mosquitto_settings()["listener"][0]
    port = example_config()["api"]["port"]
    assert controller["ports"] == [f"127.0.0.1:{port}:{port}"]
    assert controller["depends_on"] == {"mosquitto": {"condition": "service_healthy"}}
    user = environment["ICNN_MPC_MQTT__USERNAME"]
    rights = acl_rights()[user]
    assert ("readwrite", "+/+/+/valve/command") in rights
    assert ("read", "+/+/+/sensor/#") in rights


def test_the_simulated_room_stands_in_for_the_example_room() -> None:
    services = compose()["services"]
    sim, controller = services["sim-room"], services["controller"]
    command = sim["command"]
    config = example_config()
    assert command[0] == "sim-room"
    assert option(command, "--base") == f"icnn-mpc/{config['site']}/{config['rooms'][0]['name']}"
    assert option(command, "--host") == controller["environment"]["ICNN_MPC_MQTT__HOST"]
    assert option(command, "--port") == controller["environment"]["ICNN_MPC_MQTT__PORT"]
    rights = acl_rights()[option(command, "--username")]
    assert ("write", "+/+/+/sensor/#") in rights and ("write", "+/+/+/forecast/weather") in rights
    assert ("read", "+/+/+/valve/command") in rights
    assert sim["healthcheck"] == {"disable": True}
    assert "mosquitto" in sim["depends_on"]
    # sim-room knows every option given here, and in the fast override
    parser = build_parser("sim-room")
    parser.parse_args(command)
    fast = compose("deploy/compose.fast.yml")["services"]["sim-room"]["command"]
    parser.parse_args([w.replace("<required SIM_CLOCK_ANCHOR>", "2026-07-01T00:00:00Z")
                       for w in fast])


def test_secrets_reach_the_containers_as_files_only(tmp_path: Path) -> None:
    spec = compose()
    declared = spec["secrets"]
    for name, source in declared.items():
        assert source == {"file": f"./secrets/{name}"}, name
    subprocess.run(["sh", str(DEPLOY / "make-secrets.sh"), str(tmp_path)], check=True,
                   capture_output=True)
    assert {p.name for p in tmp_path.iterdir()} == set(declared)
    acl_users = set(acl_rights())
    mosquitto = spec["services"]["mosquitto"]
    assert set(mosquitto["secrets"]) == {f"mqtt_{user}_password" for user in acl_users}
    for name, service in spec["services"].items():
        given = set(service.get("secrets", []))
        assert given <= set(declared), name
        for key, value in service.get("environment", {}).items():
            if re.search("PASSWORD|TOKEN|SECRET", key):
                assert key.endswith("_FILE"), f"{name}: {key} would put a secret in the env"
                assert value.removeprefix("/run/secrets/") in given, (name, key, value)
    controller = spec["services"]["controller"]
    user = controller["environment"]["ICNN_MPC_MQTT__USERNAME"]
    assert controller["environment"]["ICNN_MPC_MQTT_PASSWORD_FILE"] \
        == f"/run/secrets/mqtt_{user}_password"
    assert controller["environment"]["ICNN_MPC_API_TOKEN_FILE"] == "/run/secrets/api_token"
    sim = spec["services"]["sim-room"]
    assert sim["environment"]["ICNN_MPC_MQTT_PASSWORD_FILE"] \
        == f"/run/secrets/mqtt_{option(sim['command'], '--username')}_password"


def test_make_secrets_makes_private_random_secrets_once(tmp_path: Path) -> None:
    target = tmp_path / "secrets"
    run = ["sh", str(DEPLOY / "make-secrets.sh"), str(target)]
    subprocess.run(run, check=True, capture_output=True)
    assert stat.S_IMODE(target.stat().st_mode) == 0o700
    first = {p.name: p.read_text() for p in target.iterdir()}
    assert len(set(first.values())) == len(first)
    for path in target.iterdir():
        # readable by the container's uid through the bind mount; the directory keeps others out
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
        assert re.fullmatch(r"[0-9a-f]{48}", path.read_text()), path.name
    (target / "api_token").unlink()
    subprocess.run(run, check=True, capture_output=True)
    second = {p.name: p.read_text() for p in target.iterdir()}
    assert {k: v for k, v in second.items() if k != "api_token"} \
        == {k: v for k, v in first.items() if k != "api_token"}
    assert second["api_token"] != first["api_token"]


def test_env_example_lists_every_variable_compose_reads() -> None:
    read = variables(compose_text()) | variables(compose_text("deploy/compose.fast.yml"))
    listed = env_example()
    assert set(listed) == read
    assert not [k for k in listed if re.search("PASSWORD|TOKEN", k)]
    # each value shown is the default the compose files fall back to
    for text in (compose_text(), compose_text("deploy/compose.fast.yml")):
        for match in _VARIABLE.finditer(text):
            if match["op"] == ":-":
                assert listed[match["name"]] == match["arg"], match["name"]
            else:
                assert match["op"] == ":?" and listed[match["name"]] == "", match["name"]
    (REPO / listed["CONTROLLER_CONFIG"]).resolve(strict=True)


def test_the_fast_override_puts_both_on_one_clock() -> None:
    base = compose()["services"]
    fast = compose("deploy/compose.fast.yml")
    assert set(fast) == {"services"} and set(fast["services"]) == {"controller", "sim-room"}
    clock_options = ("--clock-start", "--speed", "--clock-anchor")
    clocks = []
    for name, service in fast["services"].items():
        assert set(service) == {"command"}
        command = service["command"]
        clocks.append({o: option(command, o) for o in clock_options})
        rest = [w for i, w in enumerate(command)
                if w not in clock_options and (i == 0 or command[i - 1] not in clock_options)]
        assert rest == base[name]["command"], name
    assert clocks[0] == clocks[1]
    assert clocks[0]["--clock-anchor"] == "<required SIM_CLOCK_ANCHOR>"


def test_the_deployment_readme_names_what_it_deploys() -> None:
    readme = (DEPLOY / "README.md").read_text(encoding="utf-8")
    spec = compose()
    names = [*spec["services"], *spec["secrets"], *spec["volumes"], *acl_rights(), *env_example()]
    names += ["docker compose --profile sim up", "deploy/make-secrets.sh",
              "deploy/compose.fast.yml", "deploy/setup.sh --no-broker", DATA_DIR,
              CONFIG_IN_IMAGE, "/health", "mosquitto_passwd", "allow_anonymous false", "10001"]
    missing = [n for n in names if n not in readme]
    assert not missing, missing


def test_the_readme_commands_run_in_the_image_parse() -> None:
    """Every `docker compose run --rm controller ...` of deploy/README.md is a valid command
    line of the image's entry point, icnn-mpc."""
    readme = (DEPLOY / "README.md").read_text(encoding="utf-8").replace("\\\n", " ")
    calls = re.findall(r"^docker compose run --rm controller (.+)$", readme, re.MULTILINE)
    assert len(calls) >= 3
    for call in calls:
        argv = shlex.split(call)
        build_parser(argv[0]).parse_args(argv)
