"""``icnn-mpc demo``: a whole simulated site on this machine, in one command.

It starts, each as a child process of its own that it stops by its process id:

1. **mosquitto** on a free port of 127.0.0.1, from a configuration written to a temporary
   directory (a listener on 127.0.0.1 only, no persistence). No anonymous client: three users
   with random passwords (``controller`` and ``simroom`` for the two processes, ``viewer`` to
   read every topic of the site), each allowed only its topics, so no other user of the
   machine can read or forge the site's messages; the viewer's password is in a file of the
   temporary directory (mode 0600) whose path is printed;
2. **the models**, when none are cached: a 20-minute and a 180-minute PICNN ("mpc" variant)
   trained on the spot on 90 simulated summer days of the UMAR room (``simulate-data``, then
   ``train`` twice; about a minute on two cores). They are cached in ``OUT/models`` with the
   recipe that made them, so a second run starts at once; ``--retrain`` trains again. Nothing
   is shipped in the package: the demo shows the whole path from data to control;
3. **the simulated room** (``sim-room``) at ``--speed`` simulated seconds per second (60 by
   default: a control cycle every 20 s);
4. **the controller** (``serve``) with a random API token, handed over in its environment
   (never on a command line, where every user of the machine could read it).

It then prints the dashboard's address and the token, and a line whenever a room's mode
changes. The MPC needs 8 simulated hours of the room's history before its first decision
(the 180-minute model's lags); until then the room's thermostat decides, and the dashboard says
how far the warm-up is. Ctrl-C (SIGINT) or SIGTERM stops the controller, the room and the broker
in that order, SIGKILL after a grace period, and removes the temporary directory; every child is
also asked by the kernel to end should the demo itself be killed. The demo reads no
configuration and no file from outside the package; logs go to ``OUT/logs``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import pwd
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType
from typing import Any
from zoneinfo import ZoneInfo

from service.cli import CommandError

log = logging.getLogger(__name__)

SITE = "demo"
ROOM = "umar"
BASE = f"icnn-mpc/{SITE}/{ROOM}"
DEFAULT_START = "2026-07-01T00:00:00Z"  # 02:00 in Zurich: the MPC takes over at 10:00
DEFAULT_API_PORT = 8080
#: the models' recipe; a cache made by another recipe is trained again
RECIPE: dict[str, Any] = {"start": "2021-05-01", "days": 90, "seed": 1, "mode": "cooling",
                          "arch": "picnn", "variant": "mpc", "step_minutes": [20, 180]}
#: the long-running children, in the order they start (and stop in reverse)
SERVICES = ("mosquitto", "sim-room", "serve")
TIMEZONE = "Europe/Zurich"
#: wall-clock seconds a child gets to stop after SIGTERM before SIGKILL
STOP_GRACE_S = 15.0
#: wall-clock jitter a sensor reading may have before the controller counts it stale
JITTER_WALL_S = 0.2


class Stopped(Exception):
    """SIGINT or SIGTERM arrived while the demo was starting: stop, with exit status 0."""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="run a simulated site: broker, simulated room, controller and dashboard",
        description=(
            "Starts mosquitto on a free local port, the simulated UMAR room, and the controller "
            "with ICNN models trained on simulated data (cached in OUT/models), then prints "
            "the dashboard's address and the API token. Ctrl-C stops everything it started."
        ),
    )
    parser.add_argument("--speed", type=float, default=60.0,
                        help="simulated seconds per wall-clock second (default: %(default)g)")
    parser.add_argument("--clock-start", default=DEFAULT_START, metavar="ISO8601",
                        help="simulated time at the start (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("out/demo"),
                        help="model cache and logs (default: %(default)s)")
    parser.add_argument("--api-port", type=int, default=None,
                        help=f"dashboard and API port on 127.0.0.1 (default: {DEFAULT_API_PORT} "
                        "where free, else any free port)")
    parser.add_argument("--mqtt-port", type=int, default=None,
                        help="broker port on 127.0.0.1 (default: any free port)")
    # with seed 0 the synthetic weather from 1 July keeps the supply in cooling for days; a
    # seed whose first night is cold starts in heating (the ambient running-mean rule)
    parser.add_argument("--seed", type=int, default=0,
                        help="the simulated room's weather and noise (default: %(default)s)")
    parser.add_argument("--retrain", action="store_true",
                        help="train the models again even where a cache exists")
    parser.set_defaults(handler=run)


# -- ports and processes -----------------------------------------------------------------------
def _port_free(port: int) -> bool:
    with socket.socket() as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A TCP port of 127.0.0.1 that nothing is bound to at the moment (the kernel's choice)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _choose_port(asked: int | None, default: int | None, what: str) -> int:
    if asked is not None:
        if not (0 < asked < 65536 and _port_free(asked)):
            raise CommandError(f"--{what}-port {asked}: not a free port on 127.0.0.1")
        return asked
    if default is not None and _port_free(default):
        return default
    return free_port()


def accepts(port: int) -> bool:
    """Whether a server on 127.0.0.1:``port`` takes a TCP connection within 0.2 s."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def stop_process(proc: subprocess.Popen[Any], grace_s: float, name: str) -> int:
    """Ends ``proc`` by its process id: SIGTERM, then SIGKILL (logged, naming it ``name``) where
    it has not exited within ``grace_s``. Returns its exit status once it has exited."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            log.warning("%s (pid %d) did not stop within %.0f s: killing it", name, proc.pid,
                        grace_s)
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=grace_s)
    return int(proc.returncode)


def _die_with_parent() -> Callable[[], None] | None:
    """A pre-exec function that makes the kernel send SIGTERM to a child when the demo dies
    (Linux ``PR_SET_PDEATHSIG``), so that even a ``kill -9`` of the demo leaves nothing."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)  # loaded here: the child only calls it
    except OSError:
        return None
    prctl = libc.prctl
    pr_set_pdeathsig = 1

    def preexec() -> None:
        prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)

    return preexec


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


@dataclass
class Children:
    """The processes the demo started, stopped in reverse order by their pids."""

    logs: Path
    started: list[Child] = field(default_factory=list)
    _preexec: Callable[[], None] | None = field(default_factory=_die_with_parent)

    def start(self, name: str, argv: Sequence[str], env: dict[str, str] | None = None) -> Child:
        log_path = self.logs / f"{name}.log"
        with log_path.open("wb") as out:
            proc = subprocess.Popen(
                list(argv), stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env={**os.environ, **(env or {})},
                # a session of its own: Ctrl-C in the terminal reaches the demo only, which
                # then stops the children in order
                start_new_session=True, preexec_fn=self._preexec)
        child = Child(name, proc, log_path)
        self.started.append(child)
        return child

    def stop(self, child: Child) -> None:
        stop_process(child.proc, STOP_GRACE_S, child.name)

    def stop_all(self) -> None:
        for child in reversed(self.started):
            self.stop(child)


def _python_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]


def _say(text: str = "") -> None:
    print(text, flush=True)


# -- the models ------------------------------------------------------------------------------
def cached_models(directory: Path) -> list[Path] | None:
    """The cached model pair of :data:`RECIPE` in ``directory``, if both load; else None."""
    from models.errors import ArtifactError
    from models.icnn.artifact import load

    recipe_file = directory / "recipe.json"
    paths = [directory / f"picnn-mpc-{m}min.json" for m in RECIPE["step_minutes"]]
    try:
        if json.loads(recipe_file.read_text(encoding="utf-8")) != RECIPE:
            return None
        for path in paths:
            load(path)
    except (OSError, ValueError, ArtifactError):
        return None
    return paths


def train_models(directory: Path, children: Children, stop: threading.Event) -> list[Path]:
    """Simulate the room and train the pair of :data:`RECIPE` into ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "recipe.json").unlink(missing_ok=True)
    data = directory / "data.csv"
    steps = [("simulate-data", "simulating 90 summer days of the room", _python_cli(
        "simulate-data", "--out", str(data), "--start", RECIPE["start"], "--days",
        str(RECIPE["days"]), "--seed", str(RECIPE["seed"]), "--mode", RECIPE["mode"]))]
    paths = []
    for minutes in RECIPE["step_minutes"]:
        path = directory / f"picnn-mpc-{minutes}min.json"
        paths.append(path)
        steps.append((f"train-{minutes}min", f"training the {minutes}-minute PICNN", _python_cli(
            "train", "--data", str(data), "--arch", RECIPE["arch"], "--variant",
            RECIPE["variant"], "--step-minutes", str(minutes), "--out", str(path))))
    for name, title, argv in steps:
        begin = time.monotonic()
        _say(f"  models     {title} ...")
        child = children.start(name, argv)
        while child.proc.poll() is None:
            if stop.wait(0.2):
                children.stop(child)
                raise Stopped
        if child.proc.returncode != 0:
            raise CommandError(f"{title} failed (status {child.proc.returncode}); see "
                               f"{child.log_path}:\n{child.tail()}")
        _say(f"  models     ... done in {time.monotonic() - begin:.0f} s")
    (directory / "recipe.json").write_text(json.dumps(RECIPE, indent=1) + "\n",
                                           encoding="utf-8")
    return paths


def history_hours(paths: list[Path]) -> float:
    """Hours of room history the MPC of these models needs before its first decision."""
    from models.control.horizon import build_horizon
    from models.icnn.artifact import load
    from models.timebase import BASE_PERIOD_S

    networks = {n.icnn.step_minutes: n.icnn for n in (load(p) for p in paths)}
    return build_horizon(networks).history_periods * BASE_PERIOD_S / 3600.0


# -- configuration written for this run ----------------------------------------------------------
def mosquitto_binary() -> str:
    found = shutil.which("mosquitto") or (
        "/usr/sbin/mosquitto" if os.access("/usr/sbin/mosquitto", os.X_OK) else None)
    if found is None:
        raise CommandError("the mosquitto broker is not installed: run deploy/setup.sh (or "
                           "`apt-get install mosquitto`)")
    return found


#: the demo broker's users: each one's rights in mosquitto's acl_file syntax
BROKER_USERS: dict[str, str] = {
    "controller": "topic readwrite icnn-mpc/#",
    "simroom": "topic readwrite icnn-mpc/#",
    "viewer": "topic read icnn-mpc/#",
}


def mosquitto_passwd_binary(mosquitto: str) -> str:
    found = shutil.which("mosquitto_passwd") or shutil.which(
        "mosquitto_passwd", path=str(Path(mosquitto).parent))
    if found is None:
        raise CommandError("mosquitto_passwd is not installed (Debian's mosquitto package has "
                           "it): run deploy/setup.sh")
    return found


def write_broker_users(tmp: Path, passwd_binary: str) -> dict[str, str]:
    """Random passwords for :data:`BROKER_USERS`, hashed into ``tmp/passwd`` by
    ``mosquitto_passwd -U`` (no password on a command line), the ACL in ``tmp/acl`` and the
    viewer's password in ``tmp/mqtt-viewer-password``; every file mode 0600. Returns
    user -> password."""
    passwords = {user: secrets.token_hex(16) for user in BROKER_USERS}
    passwd = tmp / "passwd"
    _write_private(passwd, "".join(f"{user}:{pw}\n" for user, pw in passwords.items()))
    subprocess.run([passwd_binary, "-U", str(passwd)], check=True, capture_output=True,
                   timeout=30)
    _write_private(tmp / "acl", "".join(f"user {user}\n{rule}\n\n"
                                        for user, rule in BROKER_USERS.items()))
    _write_private(tmp / "mqtt-viewer-password", passwords["viewer"] + "\n")
    return passwords


def _write_private(path: Path, text: str) -> None:
    """``text`` into ``path``, readable by this user alone (mode 0600 from the start)."""
    with open(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "w",
              encoding="utf-8") as f:
        f.write(text)


def write_configs(tmp: Path, mqtt_port: int, api_port: int, models: list[Path],
                  speed: float) -> tuple[Path, Path]:
    """mosquitto's and the controller's configuration files in ``tmp`` (the broker's users
    from :func:`write_broker_users` in the same directory)."""
    broker = tmp / "mosquitto.conf"
    # mosquitto started by root switches to the user "mosquitto", and a change of user clears
    # the parent-death signal (_die_with_parent); it keeps the demo's user instead
    user = pwd.getpwuid(os.getuid()).pw_name
    broker.write_text(f"listener {mqtt_port} 127.0.0.1\nallow_anonymous false\n"
                      f"password_file {tmp / 'passwd'}\nacl_file {tmp / 'acl'}\n"
                      f"user {user}\npersistence false\nlog_dest stderr\nlog_type error\n"
                      "log_type warning\nlog_type notice\n", encoding="utf-8")
    # a reading is stale after two sensor intervals; in accelerated time the interval is
    # widened so that JITTER_WALL_S of scheduling delay does not make a signal stale
    interval_s = max(60.0, speed * JITTER_WALL_S)
    controller = tmp / "controller.toml"
    models_toml = ", ".join(json.dumps(str(p.resolve())) for p in models)
    controller.write_text("\n".join([
        f'site = "{SITE}"', f'timezone = "{TIMEZONE}"',
        "[mqtt]", 'host = "127.0.0.1"', f"port = {mqtt_port}", 'username = "controller"',
        "[api]", 'host = "127.0.0.1"', f"port = {api_port}",
        "[store]", f"path = {json.dumps(str(tmp / 'store.sqlite'))}",
        "[[rooms]]", f'name = "{ROOM}"', f"models = [{models_toml}]", "max_heat_kwh = 0.25",
        f"sensor_interval_s = {interval_s:g}", ""]), encoding="utf-8")
    return broker, controller


# -- watching the controller -----------------------------------------------------------------
def _status(api_port: int) -> dict[str, Any] | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{api_port}/status", timeout=2) as r:
            body: dict[str, Any] = json.load(r)
            return body
    except (OSError, ValueError, urllib.error.URLError):
        return None


def _healthy(api_port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{api_port}/health", timeout=1) as r:
            return bool(r.status == 200)
    except (OSError, urllib.error.URLError):
        return False


def _wait(predicate: Callable[[], bool], child: Child, stop: threading.Event, timeout_s: float,
          what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if child.proc.poll() is not None:
            raise CommandError(f"{child.name} exited with status {child.proc.returncode} "
                               f"before {what}:\n{child.tail()}")
        if time.monotonic() > deadline:
            raise CommandError(f"{child.name}: no {what} within {timeout_s:.0f} s; see "
                               f"{child.log_path}")
        if stop.wait(0.1):
            raise Stopped


def _sim_time(iso: str | None) -> str:
    """A simulated instant in the site's local time, as the dashboard shows it."""
    if not iso:
        return "?"
    when = datetime.fromisoformat(iso.replace("Z", "+00:00")).astimezone(ZoneInfo(TIMEZONE))
    return when.strftime("%Y-%m-%d %H:%M %Z")


def watch(children: Children, api_port: int, stop: threading.Event, started_s: float) -> int:
    """Print mode changes and the first MPC command until ``stop``; 1 if a child died."""
    modes: dict[str, str] = {}
    first_mpc = False
    while not stop.wait(1.0):
        for child in children.started:
            if child.name in SERVICES and child.proc.poll() is not None:
                _say(f"demo: {child.name} exited with status {child.proc.returncode}:\n"
                     f"{child.tail()}")
                return 1
        status = _status(api_port)
        if status is None:
            continue
        for name, room in status["rooms"].items():
            if modes.get(name) != room["mode"]:
                modes[name] = room["mode"]
                _say(f"[{_sim_time(status['now'])}] {name}: {room['mode']} ({room['reason']})")
            command = room.get("last_command")
            if not first_mpc and command and command["mode"] == "mpc" and command["queued"]:
                first_mpc = True
                _say(f"[{_sim_time(command['ts'])}] {name}: first MPC command, duty "
                     f"{command['duty']:.2f}, {time.monotonic() - started_s:.0f} s after the "
                     "demo started")
    return 0


# -- the command -------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    started_s = time.monotonic()
    if not (args.speed > 0 and args.speed <= 1e5):
        raise CommandError(f"--speed must be in (0, 1e5], got {args.speed}")
    from service.clock import SimClock

    SimClock.create(args.clock_start, args.speed)  # a bad --clock-start is one line here
    mosquitto = mosquitto_binary()
    ports = (_choose_port(args.mqtt_port, None, "mqtt"),
             _choose_port(args.api_port, DEFAULT_API_PORT, "api"))
    out: Path = args.out
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if not stop.is_set():
            print(f"\ndemo: {signal.Signals(signum).name}: stopping everything it started",
                  file=sys.stderr, flush=True)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    children = Children(logs)
    tmp = Path(tempfile.mkdtemp(prefix="icnn-mpc-demo-"))
    try:
        return _run(args, mosquitto, ports, out, tmp, children, stop, started_s)
    except Stopped:
        return 0
    finally:
        children.stop_all()
        shutil.rmtree(tmp, ignore_errors=True)
        for s, handler in previous.items():
            signal.signal(s, handler)
        stopped = [f"{c.name} (pid {c.proc.pid})" for c in reversed(children.started)
                   if c.name in SERVICES]
        if stopped:
            _say("demo: stopped " + ", ".join(stopped))


def _run(args: argparse.Namespace, mosquitto: str, ports: tuple[int, int], out: Path,
         tmp: Path, children: Children, stop: threading.Event, started_s: float) -> int:
    _say(f"icnn-mpc demo: the simulated UMAR room under ICNN-MPC at {args.speed:g}x real time")
    models = None if args.retrain else cached_models(out / "models")
    if models is None:
        models = train_models(out / "models", children, stop)
    else:
        _say(f"  models     cached in {out / 'models'} (--retrain to train them again)")
    mqtt_port, api_port = ports
    passwords = write_broker_users(tmp, mosquitto_passwd_binary(mosquitto))
    broker_conf, controller_conf = write_configs(tmp, mqtt_port, api_port, models, args.speed)

    broker = children.start("mosquitto", [mosquitto, "-c", str(broker_conf)])
    _wait(lambda: accepts(mqtt_port), broker, stop, 10.0, "listener")
    _say(f"  broker     mqtt://127.0.0.1:{mqtt_port} (mosquitto, pid {broker.proc.pid}); "
         f"read-only user viewer, password in {tmp / 'mqtt-viewer-password'}")

    # one time base for the room and the controller: the same start, speed and anchor
    anchor = datetime.fromtimestamp(int(time.time()), tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    clock = ["--clock-start", args.clock_start, "--speed", f"{args.speed:g}",
             "--clock-anchor", anchor]
    room = children.start("sim-room", _python_cli(
        "sim-room", "--host", "127.0.0.1", "--port", str(mqtt_port), "--base", BASE,
        "--seed", str(args.seed), "--username", "simroom", *clock),
        env={"ICNN_MPC_MQTT_PASSWORD": passwords["simroom"]})
    _say(f"  room       {BASE} (sim-room, pid {room.proc.pid})")

    token = secrets.token_hex(16)
    serve = children.start("serve", _python_cli("serve", "--config", str(controller_conf),
                                                *clock),
                           env={"ICNN_MPC_API_TOKEN": token,
                                "ICNN_MPC_MQTT_PASSWORD": passwords["controller"]})
    _wait(lambda: _healthy(api_port), serve, stop, 60.0, "answer on /health")
    history_h = history_hours(models)
    _say(f"  controller serve, pid {serve.proc.pid}; logs in {out / 'logs'}")
    _say()
    _say(f"  dashboard  http://127.0.0.1:{api_port}/")
    _say(f"  API token  {token}   (the dashboard asks for it to set an override)")
    _say()
    _say(f"  The MPC needs {history_h:g} simulated hours of history first "
         f"({history_h * 3600 / args.speed / 60:.1f} min at {args.speed:g}x); until then the "
         "thermostat decides.")
    _say("  Ctrl-C stops everything.")
    return watch(children, api_port, stop, started_s)
