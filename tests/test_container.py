"""The image and the compose files, run for real on a Docker engine.

One module-scoped site: the serving image built from the working tree, the broker, the
controller and the simulated room of ``docker-compose.yml`` + ``deploy/compose.sim.yml`` +
``deploy/compose.fast.yml``, under a project name of its own, on free loopback ports, with
fresh secrets. What ``tests/container/compose.test.yml`` adds: a local Debian base image
(``tests/container/make-base-image.sh``, debootstrap; made once, then kept by the engine) in
place of ``python:3.11-slim``, a broker image from the same base with Debian's mosquitto in
place of ``eclipse-mosquitto:2``, pip's configuration and CA bundle as build secrets, and
2-second health checks.

Where no engine answers, the test starts ``dockerd`` itself (Debian's docker.io, which
``deploy/setup.sh --dev`` installs) with a data root of its own that is kept for the next run
(``ICNN_MPC_TEST_DOCKER_ROOT``, default ``/var/tmp/icnn-mpc-test-docker``), and stops it by its
process id at the end. Without a Docker client, an engine, root (to start one), debootstrap
(for a missing base image) or Docker Compose v2, every test here is skipped with the reason.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from service_harness import free_port, stop_process

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
CONTAINER = REPO / "tests" / "container"
BASE_IMAGE = "icnn-mpc-base:bookworm"
MOSQUITTO_IMAGE = "icnn-mpc-test-mosquitto:bookworm"
TEST_IMAGE = "icnn-mpc:container-test"
ROOM_BASE = "icnn-mpc/nest/bedroom-1"  # the example configuration's room, as compose.sim.yml
SIZE_LIMIT = 400_000_000  # bytes: the serving image (deploy/README.md)
OWN_ENGINE_RUN = Path("/run/icnn-mpc-test-docker")


def _log(message: str) -> None:
    print(f"test_container: {message}", file=sys.stderr, flush=True)


def _run(argv: list[str], *, env: dict[str, str] | None = None, timeout: float = 600,
         check: bool = True, input: str | None = None) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout,
                          input=input)
    if check and done.returncode != 0:
        raise AssertionError(f"{' '.join(argv[:4])} ... exited {done.returncode}:\n"
                             f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done


# -- the engine ------------------------------------------------------------------------------


def _answers(docker: str, env: dict[str, str]) -> bool:
    try:
        done = subprocess.run([docker, "version", "--format", "{{.Server.Version}}"], env=env,
                              capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return False
    return done.returncode == 0 and bool(done.stdout.strip())


@dataclass
class Engine:
    docker: str
    env: dict[str, str]
    process: subprocess.Popen[bytes] | None = None  # the dockerd this test started

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        stop_process(self.process, 60.0, "dockerd")
        _log(f"stopped the dockerd it started (pid {self.process.pid})")


def _start_engine(docker: str, env: dict[str, str]) -> Engine:
    dockerd = shutil.which("dockerd") or ("/usr/sbin/dockerd"
                                          if os.access("/usr/sbin/dockerd", os.X_OK) else None)
    if dockerd is None:
        pytest.skip("no Docker engine answers and there is no dockerd to start "
                    "(Debian's docker.io: deploy/setup.sh --dev)")
    if os.geteuid() != 0:
        pytest.skip("no Docker engine answers, and starting dockerd needs root")
    data_root = Path(os.environ.get("ICNN_MPC_TEST_DOCKER_ROOT",
                                    "/var/tmp/icnn-mpc-test-docker"))
    data_root.mkdir(parents=True, exist_ok=True)
    OWN_ENGINE_RUN.mkdir(parents=True, exist_ok=True)
    socket_path = OWN_ENGINE_RUN / "docker.sock"
    pid_file = OWN_ENGINE_RUN / "dockerd.pid"
    if pid_file.exists():  # left by a run that was killed: that dockerd may still be ours
        try:
            stale = int(pid_file.read_text().strip())
            if Path(f"/proc/{stale}/cmdline").read_bytes().find(str(data_root).encode()) >= 0:
                os.kill(stale, signal.SIGTERM)
                for _ in range(100):
                    if not Path(f"/proc/{stale}").exists():
                        break
                    time.sleep(0.2)
        except (ValueError, OSError):
            pass
        pid_file.unlink(missing_ok=True)
    log_path = data_root / "dockerd.log"
    env = {**env, "DOCKER_HOST": f"unix://{socket_path}"}
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            [dockerd, "--data-root", str(data_root / "root"), "--exec-root",
             str(OWN_ENGINE_RUN / "exec"), "--pidfile", str(pid_file), "--host",
             f"unix://{socket_path}"],
            stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True)
    engine = Engine(docker, env, process)
    deadline = time.monotonic() + 90
    while not _answers(docker, env):
        if process.poll() is not None or time.monotonic() > deadline:
            engine.stop()
            tail = log_path.read_text(errors="replace").splitlines()[-5:]
            pytest.skip("dockerd could not start: " + " | ".join(tail))
        time.sleep(0.5)
    _log(f"started dockerd (pid {process.pid}, data root {data_root})")
    return engine


@pytest.fixture(scope="module")
def engine() -> Iterator[Engine]:
    docker = shutil.which("docker")
    if docker is None:
        pytest.skip("no docker client (Debian's docker.io: deploy/setup.sh --dev)")
    env = dict(os.environ)
    if _answers(docker, env):
        started = Engine(docker, env)
    elif "DOCKER_HOST" in os.environ:
        pytest.skip(f"the engine at DOCKER_HOST={os.environ['DOCKER_HOST']} does not answer")
    else:
        started = _start_engine(docker, env)
    try:
        yield started
    finally:
        started.stop()


# -- compose and the images ------------------------------------------------------------------


def _compose_binary(docker: str, env: dict[str, str]) -> list[str]:
    """Docker Compose v2: the Go binary of the compose-go package (its Python wrapper exits 0
    on errors, so it is not used), else the docker CLI's plugin."""
    spec = importlib.util.find_spec("compose")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).parent / "docker-compose"
        if binary.is_file() and os.access(binary, os.X_OK):
            done = subprocess.run([str(binary), "version"], capture_output=True, text=True)
            if done.returncode == 0 and "v2." in done.stdout:
                return [str(binary)]
    done = subprocess.run([docker, "compose", "version"], capture_output=True, text=True,
                          env=env)
    if done.returncode == 0:
        return [docker, "compose"]
    pytest.skip("no Docker Compose v2 (the compose-go package of the dev extra, x86-64 Linux, "
                "or the docker compose plugin)")


def _pip_build_config(directory: Path) -> tuple[Path, Path]:
    """pip's configuration and CA bundle of this machine, for the build's secrets: the
    settings that hold no path of this machine (those would not exist inside the build)."""
    listed = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True,
                            text=True).stdout
    settings: dict[str, str] = {}
    cert = os.environ.get("PIP_CERT", "")
    for line in listed.splitlines():
        key, sep, value = line.partition("=")
        if not sep:
            continue
        name = key.rsplit(".", 1)[-1]
        value = value.strip().strip("'\"")
        if name == "cert" and not cert:
            cert = value
        kept = [v for v in value.split() if not v.startswith(("/", "file:", "."))]
        if kept and name not in ("cert", "client-cert", "constraint", "requirement"):
            settings[name] = " ".join(kept)
    conf = directory / "pip.conf"
    conf.write_text("[global]\n" + "".join(f"{k} = {v}\n" for k, v in sorted(settings.items())),
                    encoding="utf-8")
    for candidate in (cert, os.environ.get("SSL_CERT_FILE", ""),
                      "/etc/ssl/certs/ca-certificates.crt"):
        if candidate and Path(candidate).is_file():
            return conf, Path(candidate)
    empty = directory / "no-ca.pem"  # no bundle: the build's own
    empty.write_text("", encoding="utf-8")
    return conf, empty


def _debian_mirror() -> str:
    for source in sorted(Path("/etc/apt/sources.list.d").glob("*.sources")):
        for line in source.read_text(errors="replace").splitlines():
            match = re.match(r"URIs:\s*(\S+/debian)/?\s*$", line)
            if match:
                return match[1]
    return "http://deb.debian.org/debian"


def _ensure_base_image(engine: Engine) -> None:
    if _run([engine.docker, "image", "inspect", BASE_IMAGE], env=engine.env,
            check=False).returncode == 0:
        return
    if os.geteuid() != 0:
        pytest.skip(f"the base image {BASE_IMAGE} is missing and debootstrap needs root")
    if shutil.which("debootstrap") is None and not os.access("/usr/sbin/debootstrap", os.X_OK):
        pytest.skip(f"the base image {BASE_IMAGE} is missing and debootstrap is not installed "
                    "(deploy/setup.sh --dev)")
    start = time.monotonic()
    _run(["sh", str(CONTAINER / "make-base-image.sh"), BASE_IMAGE, _debian_mirror()],
         env=engine.env, timeout=900)
    _log(f"made {BASE_IMAGE} by debootstrap in {time.monotonic() - start:.0f} s")


@dataclass
class Site:
    engine: Engine
    compose: list[str]
    project: str
    env: dict[str, str]
    secrets: Path
    mqtt_port: int
    api_port: int
    volumes_before: set[str]
    pip_conf: Path
    timings: dict[str, float] = field(default_factory=dict)

    SIM = ("docker-compose.yml", "deploy/compose.sim.yml", "deploy/compose.fast.yml",
           "tests/container/compose.test.yml", "tests/container/compose.test-sim.yml")
    LIVE = ("docker-compose.yml", "tests/container/compose.test.yml")

    def run(self, *args: str, files: tuple[str, ...] = SIM, check: bool = True,
            timeout: float = 600, env: dict[str, str] | None = None,
            ) -> subprocess.CompletedProcess[str]:
        argv = [*self.compose, "--project-name", self.project, "--project-directory", str(REPO)]
        for name in files:
            argv += ["-f", str(REPO / name)]
        return _run([*argv, *args], env=env or self.env, check=check, timeout=timeout)

    def states(self, files: tuple[str, ...] = SIM) -> dict[str, tuple[str, str]]:
        """service -> (state, health) of the project's containers."""
        listed = self.run("ps", "--all", "--format", "json", files=files).stdout
        containers = [json.loads(line) for line in listed.splitlines() if line.strip()]
        if len(containers) == 1 and isinstance(containers[0], list):  # older compose: one list
            containers = containers[0]
        return {c["Service"]: (c["State"], c.get("Health", "")) for c in containers}

    def up(self, files: tuple[str, ...] = SIM) -> subprocess.CompletedProcess[str]:
        """`up --detach`, then until the broker and the controller are healthy (`--wait` fails
        on sim-room, whose health check is disabled)."""
        done = self.run("up", "--detach", files=files, timeout=300)
        deadline = time.monotonic() + 180
        while True:
            states = self.states(files)
            if all(states.get(s, ("", ""))[1] == "healthy" for s in ("mosquitto", "controller")):
                return done
            if time.monotonic() > deadline:
                raise AssertionError(f"not healthy within 180 s: {states}")
            time.sleep(1)

    def docker(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        return _run([self.engine.docker, *args], env=self.engine.env, check=check)

    def password(self, user: str) -> str:
        return (self.secrets / f"mqtt_{user}_password").read_text().strip()

    def status(self) -> dict[str, Any]:
        import urllib.request

        with urllib.request.urlopen(f"http://127.0.0.1:{self.api_port}/status",
                                    timeout=5) as answer:
            return json.load(answer)  # type: ignore[no-any-return]

    def volumes(self) -> set[str]:
        return set(self.docker("volume", "ls", "-q").stdout.split())


@pytest.fixture(scope="module")
def site(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    compose = _compose_binary(engine.docker, engine.env)
    work = tmp_path_factory.mktemp("container")
    secrets = work / "secrets"
    subprocess.run(["sh", str(REPO / "deploy" / "make-secrets.sh"), str(secrets)], check=True,
                   capture_output=True)
    pip_conf, pip_cert = _pip_build_config(work)
    mqtt_port, api_port = free_port(), free_port()
    anchor = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    env = {**engine.env, "SECRETS_DIR": str(secrets), "MQTT_PUBLISH": f"127.0.0.1:{mqtt_port}",
           "API_PUBLISH": f"127.0.0.1:{api_port}", "SIM_CLOCK_ANCHOR": anchor,
           "SIM_SPEED": "60", "MOSQUITTO_IMAGE": MOSQUITTO_IMAGE,
           "TEST_BASE_IMAGE": BASE_IMAGE, "TEST_IMAGE": TEST_IMAGE,
           "TEST_PIP_CONF": str(pip_conf), "TEST_PIP_CERT": str(pip_cert)}
    for name in ("CONTROLLER_CONFIG", "COMPOSE_FILE", "COMPOSE_PROFILES", "COMPOSE_PROJECT_NAME"):
        env.pop(name, None)
    start = time.monotonic()
    _ensure_base_image(engine)
    project = f"icnn-mpc-test-{uuid.uuid4().hex[:8]}"
    site = Site(engine, compose, project, env, secrets, mqtt_port, api_port, set(), pip_conf)
    site.timings["base image"] = time.monotonic() - start
    site.volumes_before = site.volumes()
    try:
        start = time.monotonic()
        # one build of the image (sim-room has the same), not two at once
        site.run("build", "mosquitto", "controller", timeout=1200)
        site.timings["build"] = time.monotonic() - start
        start = time.monotonic()
        site.up()
        site.timings["up"] = time.monotonic() - start
        yield site
    finally:
        for files in (Site.SIM, Site.LIVE):
            site.run("down", "--volumes", "--remove-orphans", "--timeout", "10", files=files,
                     check=False)
        if engine.process is not None:  # an engine of the test's own: drop replaced images
            site.docker("image", "prune", "--force", check=False)
        _log(f"{project}: " + ", ".join(f"{k} {v:.0f} s" for k, v in site.timings.items()))


# -- the image -------------------------------------------------------------------------------


#: five simulated days of the default room, the linear form fitted on four and gated on the last
COMMISSION_PROBE = """
import sys
from models.icnn import armax, gate
from models.room.simdata import SimulationConfig, simulate
from models.weather.synthetic import synthetic_weather
from service.commissioning import grid_of
from service.store import GridRow
t0 = 1610236800
table = simulate(synthetic_weather(t0 - 4 * 86400, 10, seed=1),
                 SimulationConfig(start_s=t0, days=5, seed=1, mode="heating"))
rows = [GridRow(int(t), *(float(c[i]) for c in table.columns()))
        for i, t in enumerate(table.time_s)]
grid = grid_of(rows, "image")
settings = gate.GateSettings(holdout_days=1)
model, _ = armax.fit_on_grid(grid, 20, ~settings.holdout_mask(grid))
report = gate.judge(model, grid, settings)
print(report.reason)
sys.exit(0 if report.accepted and "torch" not in sys.modules else 1)
"""




def test_the_serving_image_is_small_and_has_no_torch(site: Site) -> None:
    size = int(site.docker("image", "inspect", "--format", "{{.Size}}", TEST_IMAGE).stdout)
    _log(f"{TEST_IMAGE}: {size / 1e6:.0f} MB")
    assert size < SIZE_LIMIT, f"{size / 1e6:.0f} MB"
    probe = ("import importlib.util as u, sys; "
             "sys.exit(any(u.find_spec(m) for m in ('torch', 'matplotlib')))")
    site.docker("run", "--rm", "--entrypoint", "python3", TEST_IMAGE, "-c", probe)
    # what serve imports, imported in the image
    site.docker("run", "--rm", "--entrypoint", "python3", TEST_IMAGE, "-c",
                "import sys, service.cli.serve, service.runtime, service.api.app; "
                "sys.exit('torch' in sys.modules)")
    # commissioning's training job fits the linear form and gates it in the image, no torch
    site.docker("run", "--rm", "--entrypoint", "python3", TEST_IMAGE, "-c", COMMISSION_PROBE)


def test_no_secret_and_no_index_is_in_the_image_or_its_history(site: Site) -> None:
    history = site.docker("history", "--no-trunc", "--format", "{{.CreatedBy}}",
                          TEST_IMAGE).stdout
    assert "index-url" not in history.lower() and "PIP_EXTRA_INDEX_URL" not in history
    assert not re.search(r"PIP_CERT=(?!/run/secrets/pipcert\b)", history)
    urls = set(re.findall(r"\b[a-z+]+://[^\s'\"]+", history))
    assert {u for u in urls if not u.startswith("http://127.0.0.1:")} == set(), urls
    secrets = [p.read_text().strip() for p in site.secrets.iterdir()]
    secrets += [v.strip() for line in site.pip_conf.read_text().splitlines()[1:]
                for v in line.partition("=")[2].split() if len(v.strip()) > 8]
    assert not [s for s in secrets if s in history]
    site.docker("run", "--rm", "--entrypoint", "sh", TEST_IMAGE, "-c",
                "test ! -e /etc/pip.conf && test ! -e /run/secrets/pipcert")


# -- the running site ------------------------------------------------------------------------


class _Client:
    def __init__(self, site: Site, user: str | None) -> None:
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
        if user is not None:
            self.client.username_pw_set(user, site.password(user))
        self.reason: Any = None
        self.messages: list[tuple[str, bytes, bool]] = []
        self.client.on_connect = self._on_connect
        self.client.on_message = lambda c, u, m: self.messages.append((m.topic, m.payload,
                                                                       bool(m.retain)))
        self.client.connect("127.0.0.1", site.mqtt_port)
        self.client.loop_start()
        deadline = time.monotonic() + 10
        while self.reason is None and time.monotonic() < deadline:
            time.sleep(0.05)

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any,
                    properties: Any) -> None:
        self.reason = reason

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
        # paho closes its internal socket pair only when the client is freed: break the
        # reference cycle through the callbacks (as tests/secure_broker.py does)
        self.client.on_connect = self.client.on_message = None


def _commands(site: Site, count: int = 2, timeout: float = 30) -> list[dict[str, Any]]:
    """The room's next valve commands as the gateway reads them (the retained one left out)."""
    client = _Client(site, "gateway")
    try:
        assert client.reason is not None and not client.reason.is_failure, client.reason
        client.client.subscribe(f"{ROOM_BASE}/valve/command", qos=1)
        deadline = time.monotonic() + timeout
        while True:
            fresh = [json.loads(p) for _, p, retained in client.messages if not retained]
            if len(fresh) >= count or time.monotonic() > deadline:
                return fresh
            time.sleep(0.1)
    finally:
        client.close()


def _store_readings(site: Site) -> int:
    probe = ("import sqlite3; print(sqlite3.connect('file:/var/lib/icnn-mpc/store.sqlite?mode=ro',"
             " uri=True).execute('select count(*) from readings').fetchone()[0])")
    done = site.run("exec", "-T", "controller", "python3", "-c", probe)
    return int(done.stdout.strip())


def test_every_container_is_healthy_and_the_controller_is_uid_10001(site: Site) -> None:
    states = site.states()
    assert states == {"mosquitto": ("running", "healthy"), "controller": ("running", "healthy"),
                      "sim-room": ("running", "")}, states
    assert site.run("exec", "-T", "controller", "id", "-u").stdout.strip() == "10001"
    assert site.run("exec", "-T", "sim-room", "id", "-u").stdout.strip() == "10001"
    # the health check passes, and the password is not among mosquitto_sub's arguments (what
    # the host's process list shows): a stand-in first on PATH records them
    record = ("mkdir -p /tmp/argv && printf '#!/bin/sh\\necho \"$*\" > /tmp/argv/args\\n"
              "exec /usr/bin/mosquitto_sub \"$@\"\\n' > /tmp/argv/mosquitto_sub && "
              "chmod +x /tmp/argv/mosquitto_sub && PATH=/tmp/argv:$PATH "
              "sh /mosquitto/config/healthcheck.sh && cat /tmp/argv/args")
    arguments = site.run("exec", "-T", "mosquitto", "sh", "-c", record).stdout
    assert "$SYS/broker/uptime" in arguments and site.password("controller") not in arguments


def test_an_anonymous_client_is_refused(site: Site) -> None:
    client = _Client(site, None)
    try:
        assert client.reason is not None and client.reason.is_failure, client.reason
    finally:
        client.close()


def test_the_controllers_commands_reach_the_simulated_room(site: Site) -> None:
    commands = _commands(site)
    assert commands and all(c["mode"] in ("thermostat", "mpc") for c in commands), commands
    status = site.status()
    assert status["broker_connected"] is True
    signals = status["rooms"]["bedroom-1"]["signals"]
    assert signals["room_temperature"]["fresh"] is True, signals  # the simulated room's sensor
    # the simulated room counted them (its last log line when it stops)
    site.run("stop", "--timeout", "10", "sim-room")
    logs = site.run("logs", "--no-log-prefix", "sim-room").stdout
    accepted = re.findall(r"sim-room stopped: .*commands_accepted=(\d+)", logs)
    assert accepted and int(accepted[-1]) > 0, logs[-2000:]
    site.run("start", "sim-room")


def test_down_and_up_keep_the_store_and_leave_no_anonymous_volume(site: Site) -> None:
    deadline = time.monotonic() + 90  # the store writes a row at each cycle: every 20 s here
    while (before := _store_readings(site)) == 0 and time.monotonic() < deadline:
        time.sleep(1)
    assert before > 0
    last_seq = max(c["seq"] for c in _commands(site, count=1))
    # the commands after the restart continue the sequence (from the store and the broker's
    # retained command, both on their volumes)
    start = time.monotonic()
    site.run("down", "--timeout", "10")
    site.timings["down"] = time.monotonic() - start
    left = site.volumes() - site.volumes_before
    assert left == {f"{site.project}_icnn-mpc-data", f"{site.project}_mosquitto-data"}, left
    start = time.monotonic()
    site.up()
    site.timings["up again"] = time.monotonic() - start
    assert _store_readings(site) >= before
    after = _commands(site, count=2)
    assert after and max(c["seq"] for c in after) > last_seq, (last_seq, after)
    assert site.volumes() - site.volumes_before == left


def test_going_live_refuses_the_simulated_room_and_names_it(site: Site) -> None:
    """docker-compose.yml alone (a real site) gives the broker no password for the simulated
    room: the one still running is refused, and compose names it an orphan."""
    up = site.up(files=Site.LIVE)
    assert re.search(r"orphan containers \(\[[^]]*sim-room", up.stdout + up.stderr), up.stderr
    broker = site.run("logs", "--no-log-prefix", "mosquitto", files=Site.LIVE).stdout
    assert "user simroom cannot log in" in broker
    deadline = time.monotonic() + 30
    while True:
        logs = site.run("logs", "--no-log-prefix", "--since", "60s", "sim-room").stdout
        if "refused the connection: Not authorized" in logs or time.monotonic() > deadline:
            break
        time.sleep(1)
    assert "refused the connection: Not authorized" in logs, logs[-2000:]
    # and a mistyped configuration file stops `up`; Docker makes no directory in its place
    typo = REPO / "deploy" / "no-such-controller.toml"
    failed = site.run("up", "--detach", "--no-deps", "--force-recreate", "controller",
                      files=Site.LIVE, check=False,
                      env={**site.env, "CONTROLLER_CONFIG": str(typo)})
    assert failed.returncode != 0 and not typo.exists(), failed.stderr
    site.run("down", "--timeout", "10", "--remove-orphans", files=Site.LIVE)
    assert site.run("ps", "--all", "--quiet").stdout.strip() == ""
