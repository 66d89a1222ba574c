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
import tempfile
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


def stages() -> dict[str, list[Instruction]]:
    """The Dockerfile's build stages by name ("" for the unnamed last one), FROM first."""
    named: dict[str, list[Instruction]] = {}
    current: list[Instruction] = []
    for instruction in dockerfile():
        if instruction.keyword == "FROM":
            words = instruction.args.split()
            name = words[2] if len(words) == 3 and words[1].upper() == "AS" else ""
            current = named.setdefault(name, [])
        current.append(instruction)
    return named


def global_args() -> dict[str, str]:
    """The ARGs before the first FROM, with their defaults."""
    args: dict[str, str] = {}
    for instruction in dockerfile():
        if instruction.keyword == "FROM":
            break
        if instruction.keyword == "ARG":
            name, _, default = instruction.args.partition("=")
            args[name] = default
    return args


def setup_calls(instructions: list[Instruction]) -> list[list[str]]:
    """The options of every deploy/setup.sh call in these RUN lines."""
    calls = []
    for run in only(instructions, "RUN"):
        for match in re.finditer(r"deploy/setup\.sh((?: --[a-z-]+)*)", run.args):
            calls.append(match[1].split())
    return calls


def test_the_image_installs_with_setup_sh_like_the_readme() -> None:
    args = global_args()
    assert args["BASE_IMAGE"] == "python:3.11-slim-bookworm"
    assert args["VARIANT"] == "serve"
    named = stages()
    assert list(named) == ["base", "packages-serve", "packages-train", ""]
    assert named["base"][0].args == "${BASE_IMAGE} AS base"
    assert named["packages-serve"][0].args == named["packages-train"][0].args.replace(
        "packages-train", "packages-serve") == "base AS packages-serve"
    assert named[""][0].args == "packages-${VARIANT}"
    # first the packages alone (a layer that only pyproject.toml and the constraints change),
    # then the code and the project without its packages
    assert setup_calls(named["base"]) == []
    assert setup_calls(named["packages-serve"]) == [["--serve-only", "--no-broker", "--deps-only"]]
    assert setup_calls(named["packages-train"]) == [["--no-broker", "--deps-only"]]
    assert setup_calls(named[""]) == [["--no-broker", "--no-deps"]]
    copied_first = {src for i in named["base"] if i.keyword == "COPY"
                    for src in shlex.split(i.args)[:-1]}
    assert copied_first == {"pyproject.toml", "constraints.txt", "deploy/setup.sh"}
    final = named[""]
    install = next(i for i in final if "deploy/setup.sh" in i.args)
    copied_then = {src for i in final[: final.index(install)] if i.keyword == "COPY"
                   for src in shlex.split(i.args)[:-1]}
    assert copied_then == {"README.md", "models", "service"}
    runs = only(dockerfile(), "RUN")
    assert not any(re.search(r"\bpip3? install\b|-m pip\b", r.args) for r in runs), \
        "packages are installed by deploy/setup.sh only"
    # setup.sh installs the pinned versions, the project itself offline
    setup = (DEPLOY / "setup.sh").read_text(encoding="utf-8")
    assert re.search(r"pip.*-c constraints\.txt -r ", setup)
    assert re.search(r"pip.*-c constraints\.txt -e ", setup)
    assert "--no-deps --no-build-isolation --no-index -e ." in setup
    # the README's commands and the CI run the same script
    assert "deploy/setup.sh" in (REPO / "README.md").read_text(encoding="utf-8")
    makefile = (REPO / "Makefile").read_text(encoding="utf-8")
    assert re.search(r"^test:.*\n\tdeploy/setup\.sh --dev$", makefile, re.MULTILINE)
    assert "make test" in (REPO / ".ci" / "run").read_text(encoding="utf-8")


def test_setup_sh_knows_every_option_it_is_given() -> None:
    usage = subprocess.run(["bash", str(DEPLOY / "setup.sh"), "--help"], capture_output=True,
                           text=True, check=True).stdout
    known = set(re.findall(r"--[a-z-]+", usage)) - {"--help"}
    assert known == {"--dev", "--serve-only", "--no-broker", "--deps-only", "--no-deps"}
    given: set[str] = set()
    for name in ("Dockerfile", "Makefile", "README.md", "deploy/README.md"):
        text = (REPO / name).read_text(encoding="utf-8")
        for call in re.findall(r"deploy/setup\.sh((?: --[a-z-]+)*)", text):
            given |= set(call.split())
    assert given and given <= known, given - known
    for wrong, message in ((["--no-such-option"], "unknown option '--no-such-option'"),
                           (["--dev", "--serve-only"], "exclude each other"),
                           (["--deps-only", "--no-deps"], "exclude each other")):
        refused = subprocess.run(["bash", str(DEPLOY / "setup.sh"), *wrong],
                                 capture_output=True, text=True)
        assert refused.returncode == 2 and message in refused.stderr, (wrong, refused.stderr)


def test_the_serving_install_has_no_torch_and_training_has_the_cpu_build() -> None:
    with (REPO / "pyproject.toml").open("rb") as f:
        pyproject = tomllib.load(f)
    project = pyproject["project"]

    def normal(name: str) -> str:  # PEP 503
        return re.sub(r"[-_.]+", "-", name).lower()

    def names(requirements: list[str]) -> set[str]:
        return {normal(re.split(r"[\s<>=!~;\[]", r, maxsplit=1)[0]) for r in requirements}

    assert not names(project["dependencies"]) & {"torch", "matplotlib"}
    extras = project["optional-dependencies"]
    assert names(extras["train"]) == {"torch", "matplotlib"}
    assert "icnn-mpc[train]" in extras["dev"]  # the tests train models
    assert "compose-go" in names(extras["dev"])  # the container test's Docker Compose v2
    # setuptools: the build backend and, for torch (>=77.0.3) and osqp, a run-time package
    assert pyproject["build-system"]["requires"] == ["setuptools>=77.0.3"]
    constraints = (REPO / "constraints.txt").read_text(encoding="utf-8")
    assert re.search(r"^torch==\d+\.\d+\.\d+$", constraints, re.MULTILINE)
    (setuptools,) = re.findall(r"^setuptools==(\d+)\.(\d+)\.(\d+)$", constraints, re.MULTILINE)
    assert tuple(map(int, setuptools)) >= (77, 0, 3)
    pinned = {normal(line.partition("==")[0]) for line in constraints.splitlines()
              if "==" in line and not line.startswith("#")}
    wanted = names(project["dependencies"]) | names(extras["train"]) | names(extras["dev"])
    assert wanted - {"icnn-mpc"} <= pinned, "not pinned in constraints.txt"
    named = stages()
    serve = " ".join(r.args for r in only(named["packages-serve"], "RUN"))
    assert "torch came in" in serve  # the serving build stops where torch came in
    # the training build stops, in one line, where pip took a CUDA build of torch
    train = " ".join(r.args for r in only(named["packages-train"], "RUN"))
    assert "torch.version.cuda and" in train and "is a CUDA build" in train
    pipconf = (DEPLOY / "pip-torch-cpu.conf").read_text(encoding="utf-8")
    assert "extra-index-url = https://download.pytorch.org/whl/cpu" in pipconf.splitlines()
    trainer = compose()["services"]["trainer"]
    assert trainer["build"]["args"] == {"VARIANT": "train"}
    assert trainer["build"]["secrets"] == ["pipconf"]
    assert compose()["secrets"]["pipconf"] == {"file": "./deploy/pip-torch-cpu.conf"}


def _python_check(stage: str) -> str:
    (run,) = only(stages()[stage], "RUN")
    (code,) = re.findall(r'\.venv/bin/python -c "([^"]+)"', run.args)
    return code


@pytest.mark.parametrize("cuda", [None, "12.8"])
def test_the_torch_checks_of_the_build_say_what_came_in(tmp_path: Path, cuda: str | None) -> None:
    """The build's one-line checks, run here against a stand-in torch package."""
    fake = tmp_path / "torch"
    fake.mkdir()
    (fake / "__init__.py").write_text(
        f"__version__ = '2.13.0'\nclass version:\n    cuda = {cuda!r}\n", encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    train = subprocess.run([sys.executable, "-c", _python_check("packages-train")], env=env,
                           capture_output=True, text=True, timeout=20)
    if cuda is None:
        assert train.returncode == 0, train.stderr
    else:
        assert train.returncode == 1
        assert train.stderr.strip().splitlines() == [
            "torch 2.13.0 is a CUDA build (CUDA 12.8): give pip the CPU index, --secret "
            "id=pipconf,src=deploy/pip-torch-cpu.conf (deploy/README.md)"]
    serve = subprocess.run([sys.executable, "-c", _python_check("packages-serve")], env=env,
                           capture_output=True, text=True, timeout=20)
    assert serve.returncode == 1
    assert serve.stderr.strip() == "torch came in: the serving image has none"


def test_pip_configuration_reaches_the_build_as_secrets_only() -> None:
    instructions = dockerfile()
    for instruction in only(instructions, "ENV") + only(instructions, "ARG"):
        assert not re.search(r"INDEX|PIP_CERT|PIP_CONFIG|https?://", instruction.args), \
            instruction
    for stage in ("packages-serve", "packages-train"):
        (run,) = only(stages()[stage], "RUN")
        mounts = re.findall(r"--mount=(\S+)", run.args)
        assert mounts == ["type=secret,id=pipconf,target=/etc/pip.conf",
                          "type=secret,id=pipcert,target=/run/secrets/pipcert"], stage
        # PIP_CERT names the mounted bundle inside this RUN only, where one was given
        assert "if [ -s /run/secrets/pipcert ]; then export PIP_CERT=/run/secrets/pipcert; fi" \
            in run.args
    assert not [r for r in only(instructions, "RUN") if "--mount" in r.args
                and not re.search(r"--mount=type=secret", r.args)]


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
                     ".git/config", "tests/test_deploy.py", "service/__pycache__/x.pyc",
                     "deploy/pip-torch-cpu.conf"):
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
        assert not re.search(r"secret|\.env\b|passwd|pip", copy.args), copy


def test_the_image_serves_the_example_configuration_on_its_data_directory() -> None:
    instructions = dockerfile()
    config = example_config()
    copies = {shlex.split(c.args)[-1]: shlex.split(c.args)[0] for c in only(instructions, "COPY")}
    assert copies[CONFIG_IN_IMAGE] == "deploy/controller.example.toml"
    entrypoint = only(instructions, "ENTRYPOINT")[-1].exec_form()
    cmd = only(instructions, "CMD")[-1].exec_form()
    assert entrypoint == ["icnn-mpc"]
    assert cmd == ["serve", "--config", CONFIG_IN_IMAGE]
    # no VOLUME: each container run without a mount there would leave an anonymous volume
    assert only(instructions, "VOLUME") == []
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


@pytest.mark.slow  # five Python children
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
    assert set(config) == {"site", "timezone", "period_s", "site_cycle_budget_s", "mqtt", "api",
                           "store", "training", "rooms"}
    assert re.fullmatch(r"[a-z0-9-]+", config["site"])
    assert 0 < config["site_cycle_budget_s"] <= 1200
    ZoneInfo(config["timezone"])
    mqtt = config["mqtt"]
    assert isinstance(mqtt["host"], str) and isinstance(mqtt["port"], int)
    assert mqtt["tls"] is False and mqtt["username"] in acl_rights()
    assert set(mqtt) <= {"host", "port", "username", "tls", "ca_file", "certfile", "keyfile",
                         "client_id", "keepalive_s", "reconnect_min_s", "reconnect_max_s",
                         "availability_topic"}
    assert (config["api"]["host"], config["api"]["port"]) == ("0.0.0.0", 8080)
    assert config["api"]["trusted_proxies"] == []
    assert {"path", "retention_days"} <= set(config["store"])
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


# -- the compose files --------------------------------------------------------------------------

SERVICE_KEYS = {"image", "build", "command", "entrypoint", "environment", "secrets", "volumes",
                "ports", "depends_on", "healthcheck", "restart", "profiles", "user", "mem_limit",
                "cpus", "logging"}
SIM = "deploy/compose.sim.yml"
FAST = "deploy/compose.fast.yml"


def site_services(*overrides: str) -> dict[str, dict[str, Any]]:
    """docker-compose.yml's services with those of the override files: a service's keys of a
    later file replace an earlier one's, lists of secrets are joined (as compose merges them)."""
    merged: dict[str, dict[str, Any]] = {k: dict(v) for k, v in compose()["services"].items()}
    for name in overrides:
        for service, spec in compose(name)["services"].items():
            into = merged.setdefault(service, {})
            for key, value in spec.items():
                if key == "secrets" and key in into:
                    into[key] = [*into[key], *[v for v in value if v not in into[key]]]
                else:
                    into[key] = value
    return merged


def bind_mounts(service: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """target -> the long-syntax bind mount of a service."""
    return {v["target"]: v for v in service["volumes"]
            if isinstance(v, dict) and v.get("type") == "bind"}


def test_the_compose_files_have_their_services_and_only_known_keys() -> None:
    spec = compose()
    assert {k for k in spec if not k.startswith("x-")} == {"name", "services", "volumes",
                                                           "secrets"}
    services = spec["services"]
    # the real site: broker and controller; "trainer" only when named (profile "train")
    assert set(services) == {"mosquitto", "controller", "trainer"}
    assert "profiles" not in services["mosquitto"] and "profiles" not in services["controller"]
    assert services["trainer"]["profiles"] == ["train"]
    # the simulated room is in a file of its own, not in a profile of this one
    sim = compose(SIM)
    assert set(sim["services"]) == {"mosquitto", "sim-room"}
    assert set(sim["services"]["mosquitto"]) == {"secrets"}
    assert "profiles" not in sim["services"]["sim-room"]
    assert services["mosquitto"]["image"] == "eclipse-mosquitto:2"
    assert "${MOSQUITTO_IMAGE:-eclipse-mosquitto:2}" in compose_text()
    every = site_services(SIM)
    for name, service in every.items():
        assert set(service) <= SERVICE_KEYS, (name, set(service) - SERVICE_KEYS)
    for name in ("controller", "sim-room"):  # one image, built from the Dockerfile
        assert every[name]["build"] == {"context": ".", "dockerfile": "Dockerfile"}
        assert every[name]["image"] == every["controller"]["image"] == "icnn-mpc:latest"
    assert services["trainer"]["image"] == "icnn-mpc:train"
    # no unbraced $VAR, which this test would not resolve
    for name in ("docker-compose.yml", SIM, FAST):
        code = [ln for ln in compose_text(name).splitlines() if not ln.lstrip().startswith("#")]
        assert not [ln for ln in code if re.search(r"\$(?![{$])", ln)], name


def test_every_service_has_a_rotated_log_and_resource_limits() -> None:
    for name, service in site_services(SIM).items():
        assert service["logging"] == {"driver": "json-file",
                                      "options": {"max-size": "10m", "max-file": "5"}}, name
        assert re.fullmatch(r"\d+[mg]", service["mem_limit"]), name
        assert 0 < float(service["cpus"]) <= 2, name


def test_no_service_leaves_an_anonymous_volume() -> None:
    """Every VOLUME of an image is mounted by name (or a tmpfs): eclipse-mosquitto:2 declares
    /mosquitto/data and /mosquitto/log, this project's image none."""
    services = site_services(SIM)
    image_volumes = {"mosquitto": {"/mosquitto/data", "/mosquitto/log"}, "controller": set(),
                     "sim-room": set(), "trainer": set()}
    named = set(compose()["volumes"])
    for name, paths in image_volumes.items():
        mounted = set()
        for volume in services[name].get("volumes", []):
            if isinstance(volume, str):
                source, target = volume.split(":")[:2]
                assert source in named or source.startswith("./"), (name, volume)
                mounted.add(target)
            else:
                assert volume["type"] in ("bind", "tmpfs", "volume"), (name, volume)
                mounted.add(volume["target"])
        assert paths <= mounted, (name, paths - mounted)
    mosquitto = {v["target"]: v for v in services["mosquitto"]["volumes"] if isinstance(v, dict)}
    assert mosquitto["/mosquitto/log"]["type"] == "tmpfs"


def test_the_broker_service_runs_the_deployed_configuration() -> None:
    mosquitto = compose()["services"]["mosquitto"]
    config = bind_mounts(mosquitto)["/mosquitto/config"]
    assert config == {"type": "bind", "source": "./deploy/mosquitto", "target": "/mosquitto/config",
                      "read_only": True, "bind": {"create_host_path": False}}
    data = [v for v in mosquitto["volumes"]
            if isinstance(v, str) and v.endswith(":/mosquitto/data")]
    assert len(data) == 1 and data[0].split(":")[0] in compose()["volumes"]
    settings = mosquitto_settings()
    assert settings["allow_anonymous"] == ["false"]
    assert settings["listener"] == ["1883"]
    assert mosquitto["ports"] == ["127.0.0.1:1883:1883"]
    assert settings["persistence_location"] == ["/mosquitto/data/"]
    # the log: on stderr (Docker's), times with their offset, no line per health probe
    assert settings["log_dest"] == ["stderr"]
    assert settings["log_timestamp_format"] == ["%Y-%m-%dT%H:%M:%S%z"]
    assert settings["connection_messages"] == ["false"]
    # every file the container reads from /mosquitto/config is in deploy/mosquitto
    entrypoint = mosquitto["entrypoint"]
    assert "command" not in mosquitto
    check = mosquitto["healthcheck"]["test"]
    assert entrypoint == ["sh", "/mosquitto/config/entrypoint.sh"]
    assert check[:2] == ["CMD", "sh"]
    texts = [" ".join(entrypoint), " ".join(check)]
    for name in ("mosquitto.conf", "entrypoint.sh", "healthcheck.sh"):
        lines = (MOSQUITTO / name).read_text().splitlines()
        texts += [line for line in lines if not line.startswith("#")]
    named = set(re.findall(r"/mosquitto/config/([\w.-]+)", "\n".join(texts)))
    assert {"entrypoint.sh", "healthcheck.sh", "acl", "mosquitto.conf", "make-passwd.sh"} <= named
    for name in named:
        assert (MOSQUITTO / name).is_file(), name
    # the entry point writes the password file where the configuration reads it, and changes
    # the owner of nothing in the read-only configuration (the image's own entry point did)
    script = (MOSQUITTO / "entrypoint.sh").read_text()
    code = "\n".join(ln for ln in script.splitlines() if not ln.startswith("#"))
    (password_file,) = settings["password_file"]
    assert re.search(rf"make-passwd\.sh /run/secrets /mosquitto/config/acl {password_file}$",
                     code, re.MULTILINE)
    assert f"chown mosquitto:mosquitto {password_file}" in code
    assert "chown -R" not in code and not re.search(r"chown .*/mosquitto/config", code)
    assert "exec /usr/sbin/mosquitto -c /mosquitto/config/mosquitto.conf" in code
    assert settings["acl_file"] == ["/mosquitto/config/acl"]
    for script_name in ("entrypoint.sh", "healthcheck.sh", "make-passwd.sh"):
        subprocess.run(["sh", "-n", str(MOSQUITTO / script_name)], check=True)


def test_the_broker_health_check_puts_no_password_on_a_command_line(tmp_path: Path) -> None:
    """healthcheck.sh hands the password to mosquitto_sub in its options file
    ($XDG_CONFIG_HOME/mosquitto_sub), never as an argument; run here with a stand-in
    mosquitto_sub that records both, and the secret's path pointed at a file of the test."""
    text = (MOSQUITTO / "healthcheck.sh").read_text()
    call = text.replace("\\\n", " ")
    (line,) = [ln for ln in call.splitlines() if re.search(r"^[A-Z_]+=\S+ mosquitto_sub ", ln)]
    assert " -P" not in line and "password" not in line, line
    secret = tmp_path / "mqtt_controller_password"
    secret.write_text("s3cret-password", encoding="utf-8")
    fake = tmp_path / "bin"
    fake.mkdir()
    record = tmp_path / "record"
    (fake / "mosquitto_sub").write_text(
        "#!/bin/sh\n"
        f"echo \"$*\" > {record}.args\n"
        f"cat \"$XDG_CONFIG_HOME/mosquitto_sub\" > {record}.options\n"
        f"stat -c %a \"$XDG_CONFIG_HOME/mosquitto_sub\" > {record}.mode\n", encoding="utf-8")
    (fake / "mosquitto_sub").chmod(0o755)
    script = tmp_path / "healthcheck.sh"
    script.write_text(text.replace("/run/secrets/mqtt_controller_password", str(secret)),
                      encoding="utf-8")
    env = {**os.environ, "PATH": f"{fake}:{os.environ['PATH']}"}
    subprocess.run(["sh", str(script)], env=env, check=True, timeout=20)
    args = Path(f"{record}.args").read_text()
    assert "s3cret-password" not in args and "-t $SYS/broker/uptime" in args
    assert Path(f"{record}.options").read_text().splitlines() == ["-u controller",
                                                                  "-P s3cret-password"]
    assert Path(f"{record}.mode").read_text().strip() == "600"
    assert not list(Path(tempfile.gettempdir()).glob("tmp.*/mosquitto_sub"))


def test_the_controller_service() -> None:
    spec = compose()
    controller = spec["services"]["controller"]
    environment = controller["environment"]
    assert controller["command"] == ["serve", "--config", CONFIG_IN_IMAGE]
    # the configuration: a file that must exist (no directory made in its place), read-only
    config = bind_mounts(controller)[CONFIG_IN_IMAGE]
    assert config == {"type": "bind", "source": "./deploy/controller.example.toml",
                      "target": CONFIG_IN_IMAGE, "read_only": True,
                      "bind": {"create_host_path": False}}
    assert "${CONTROLLER_CONFIG:-./deploy/controller.example.toml}" in compose_text()
    data = [v for v in controller["volumes"] if isinstance(v, str) and v.endswith(f":{DATA_DIR}")]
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
    trainer = spec["services"]["trainer"]
    assert trainer["volumes"] == data and "ports" not in trainer


def test_the_simulated_room_stands_in_for_the_example_room() -> None:
    services = site_services(SIM)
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
    fast = compose(FAST)["services"]["sim-room"]["command"]
    parser.parse_args([w.replace("<required SIM_CLOCK_ANCHOR>", "2026-07-01T00:00:00Z")
                       for w in fast])


def test_only_the_simulated_site_gives_the_broker_the_simulated_rooms_password() -> None:
    """A real site (docker-compose.yml alone) starts the broker without the simroom user: a
    simulated room left running is refused (tests/test_container.py runs it)."""
    user = option(site_services(SIM)["sim-room"]["command"], "--username")
    secret = f"mqtt_{user}_password"
    assert secret not in compose()["services"]["mosquitto"]["secrets"]
    assert secret not in compose()["secrets"]
    assert secret in site_services(SIM)["mosquitto"]["secrets"]
    assert compose(SIM)["secrets"] == {secret: {"file": f"./secrets/{secret}"}}


def test_secrets_reach_the_containers_as_files_only(tmp_path: Path) -> None:
    declared = {**compose()["secrets"], **compose(SIM)["secrets"]}
    run_time = {k: v for k, v in declared.items() if k != "pipconf"}  # pipconf: build only
    for name, source in run_time.items():
        assert source == {"file": f"./secrets/{name}"}, name
    subprocess.run(["sh", str(DEPLOY / "make-secrets.sh"), str(tmp_path)], check=True,
                   capture_output=True)
    assert {p.name for p in tmp_path.iterdir()} == set(run_time)
    acl_users = set(acl_rights())
    services = site_services(SIM)
    assert set(services["mosquitto"]["secrets"]) == {f"mqtt_{user}_password"
                                                     for user in acl_users}
    for name, service in services.items():
        given = set(service.get("secrets", []))
        assert given <= set(run_time), name
        for key, value in service.get("environment", {}).items():
            if re.search("PASSWORD|TOKEN|SECRET", key):
                assert key.endswith("_FILE"), f"{name}: {key} would put a secret in the env"
                assert value.removeprefix("/run/secrets/") in given, (name, key, value)
    controller = services["controller"]
    user = controller["environment"]["ICNN_MPC_MQTT__USERNAME"]
    assert controller["environment"]["ICNN_MPC_MQTT_PASSWORD_FILE"] \
        == f"/run/secrets/mqtt_{user}_password"
    assert controller["environment"]["ICNN_MPC_API_TOKEN_FILE"] == "/run/secrets/api_token"
    sim = services["sim-room"]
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


#: variables the compose files read that .env.example does not list: each is described in
#: deploy/README.md instead
NOT_IN_ENV_EXAMPLE_YET: set[str] = set()


def test_env_example_lists_every_variable_compose_reads() -> None:
    names = ("docker-compose.yml", FAST, SIM)
    read = set().union(*(variables(compose_text(n)) for n in names))
    listed = env_example()
    assert set(listed) <= read
    assert read - set(listed) <= NOT_IN_ENV_EXAMPLE_YET, read - set(listed)
    readme = (DEPLOY / "README.md").read_text(encoding="utf-8")
    assert all(f"`{name}`" in readme for name in read - set(listed))
    assert not [k for k in listed if re.search("PASSWORD|TOKEN", k)]
    # each value shown is the default the compose files fall back to
    for name in names:
        for match in _VARIABLE.finditer(compose_text(name)):
            if match["name"] not in listed:
                continue
            if match["op"] == ":-":
                assert listed[match["name"]] == match["arg"], match["name"]
            else:
                assert match["op"] == ":?" and listed[match["name"]] == "", match["name"]
    (REPO / listed["CONTROLLER_CONFIG"]).resolve(strict=True)


def test_the_fast_override_puts_both_on_one_clock() -> None:
    base = site_services(SIM)
    fast = compose(FAST)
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
    names = [*site_services(SIM), *spec["secrets"], *compose(SIM)["secrets"], *spec["volumes"],
             *acl_rights(), *env_example()]
    names += ["docker compose -f docker-compose.yml -f deploy/compose.sim.yml up",
              "deploy/make-secrets.sh", "deploy/compose.fast.yml", "deploy/compose.sim.yml",
              "deploy/setup.sh --serve-only --no-broker", "deploy/pip-torch-cpu.conf",
              "--build-arg VARIANT=train", "--build-arg BASE_IMAGE=", "--remove-orphans",
              DATA_DIR, CONFIG_IN_IMAGE, "/health", "mosquitto_passwd", "allow_anonymous false",
              "10001", "armv7", "arm64", "max-size", "mem_limit", "create_host_path",
              "--secret id=pipconf", "--secret id=pipcert", "1.52 GB", "tests/test_container.py"]
    missing = [n for n in names if n not in readme]
    assert not missing, missing


#: the sub-commands that need torch: the training image's (the compose service "trainer")
TORCH_COMMANDS = {"train", "cv", "experiment", "demo", "quickstart"}


def test_the_readme_commands_run_in_the_image_parse() -> None:
    """Every `docker compose run --rm controller|trainer ...` of deploy/README.md is a valid
    command line of the image's entry point, icnn-mpc, and what needs torch runs in the
    training image."""
    readme = (DEPLOY / "README.md").read_text(encoding="utf-8").replace("\\\n", " ")
    calls = re.findall(r"^docker compose run --rm (controller|trainer) (.+)$", readme,
                       re.MULTILINE)
    assert len(calls) >= 3 and {s for s, _ in calls} == {"controller", "trainer"}
    for service, call in calls:
        argv = shlex.split(call)
        build_parser(argv[0]).parse_args(argv)
        assert (argv[0] in TORCH_COMMANDS) == (service == "trainer"), (service, argv[0])
