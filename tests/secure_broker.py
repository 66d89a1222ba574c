"""A mosquitto with the site's own security: deploy/mosquitto/ on a free port on 127.0.0.1.

What runs is what a site runs, made the way the broker container makes it:

- ``deploy/make-secrets.sh`` writes random passwords into a temporary secrets directory;
- ``deploy/mosquitto/make-passwd.sh`` turns them into the hashed password file, one user per
  ``user`` line of ``deploy/mosquitto/acl``;
- ``deploy/mosquitto/mosquitto.conf`` is used with only its listener and file paths replaced
  (:func:`local_config`); the ACL file is the repository's own.

The broker runs in the foreground as a child of the test and is stopped by its pid
(local_broker.py).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode

from local_broker import HOST, mosquitto_binary, running_mosquitto
from service_harness import free_port

REPO = Path(__file__).resolve().parents[1]
MOSQUITTO_DIR = REPO / "deploy" / "mosquitto"


@dataclass(frozen=True)
class TlsFiles:
    """A test CA and a server certificate for 127.0.0.1 signed by it."""

    ca_file: Path
    certfile: Path
    keyfile: Path


@dataclass(frozen=True)
class SecureBroker:
    host: str
    port: int
    #: user -> password, as make-secrets.sh made them
    passwords: dict[str, str]
    #: the secrets directory (one file per secret, as compose mounts them under /run/secrets)
    secrets_dir: Path
    tls_port: int | None = None
    tls: TlsFiles | None = None


def _binary(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    for directory in ("/usr/sbin", "/usr/bin"):
        path = Path(directory) / name
        if path.is_file() and os.access(path, os.X_OK):
            return str(path)
    return None


def local_config(
    deployed: str, port: int, password_file: Path, *, tls_port: int | None = None,
    tls: TlsFiles | None = None,
) -> str:
    """The deployed mosquitto.conf for a local test broker.

    Replaced: the listener (``port`` on 127.0.0.1 instead of 1883 on all interfaces), the
    password file, the ACL file (the repository's), persistence (off). Every other line is kept.
    A line that still names a path of the container (``/mosquitto/...``) is a setting this
    function does not know: it raises, so that the test fails rather than silently testing
    another configuration.
    """
    lines: list[str] = []
    for raw in deployed.splitlines():
        line = raw.strip()
        key = line.split(maxsplit=1)[0] if line and not line.startswith("#") else ""
        if key == "listener":
            if line != "listener 1883":
                raise ValueError(f"unexpected listener line: {line!r}")
            lines.append(f"listener {port} {HOST}")
        elif key == "password_file":
            lines.append(f"password_file {password_file}")
        elif key == "acl_file":
            lines.append(f"acl_file {MOSQUITTO_DIR / 'acl'}")
        elif key == "persistence":
            lines.append("persistence false")
        elif key in ("persistence_location", "autosave_interval"):
            continue
        elif "/mosquitto/" in line and key:
            raise ValueError(f"a container path the test does not replace: {line!r}")
        else:
            lines.append(raw)
    if os.geteuid() == 0:
        # mosquitto started as root drops to the "mosquitto" user before it reads the password
        # file, which lies in a temporary directory private to root. The container gives the
        # file to that user instead (entrypoint.sh).
        lines.append("user root")
    if tls_port is not None and tls is not None:
        lines += [f"listener {tls_port} {HOST}", f"cafile {tls.ca_file}",
                  f"certfile {tls.certfile}", f"keyfile {tls.keyfile}"]
    return "\n".join(lines) + "\n"


def have_openssl() -> bool:
    return _binary("openssl") is not None


def make_tls_files(directory: Path) -> TlsFiles:
    """A throw-away CA and a server certificate for IP 127.0.0.1 (openssl; skips without it)."""
    openssl = _binary("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed")
    directory.mkdir(parents=True, exist_ok=True)
    ca_key, ca_file = directory / "ca.key", directory / "ca.crt"
    key, csr, cert = directory / "server.key", directory / "server.csr", directory / "server.crt"

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(ca_key), "-out",
        str(ca_file), "-days", "2", "-subj", "/CN=icnn-mpc test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr), "-subj",
        "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1")
    run("x509", "-req", "-in", str(csr), "-CA", str(ca_file), "-CAkey", str(ca_key),
        "-CAcreateserial", "-out", str(cert), "-days", "2", "-copy_extensions", "copy")
    return TlsFiles(ca_file, cert, key)


@contextmanager
def start_secure_broker(workdir: Path, *, with_tls: bool = False) -> Iterator[SecureBroker]:
    """A broker with deploy/mosquitto/'s configuration; skips without mosquitto installed.

    ``with_tls`` adds a TLS listener where openssl can make the certificates (``tls`` is None
    otherwise).
    """
    mosquitto_binary()  # skips without it
    if _binary("mosquitto_passwd") is None:
        pytest.skip("mosquitto (with mosquitto_passwd) is not installed")
    secrets_dir = workdir / "secrets"
    subprocess.run(["sh", str(REPO / "deploy" / "make-secrets.sh"), str(secrets_dir)],
                   check=True, capture_output=True)
    password_file = workdir / "passwd"
    subprocess.run(["sh", str(MOSQUITTO_DIR / "make-passwd.sh"), str(secrets_dir),
                    str(MOSQUITTO_DIR / "acl"), str(password_file)], check=True,
                   capture_output=True, env={**os.environ, "PATH": _path_with_sbin()})
    passwords = {
        path.name.removeprefix("mqtt_").removesuffix("_password"): path.read_text().strip()
        for path in secrets_dir.glob("mqtt_*_password")
    }
    tls = make_tls_files(workdir / "tls") if with_tls and have_openssl() else None
    port = free_port()
    tls_port = free_port() if tls is not None else None
    config = workdir / "mosquitto.conf"
    deployed = (MOSQUITTO_DIR / "mosquitto.conf").read_text(encoding="utf-8")
    config.write_text(local_config(deployed, port, password_file, tls_port=tls_port, tls=tls),
                      encoding="utf-8")
    ports = [port] if tls_port is None else [port, tls_port]
    with running_mosquitto(config, ports):
        yield SecureBroker(HOST, port, passwords, secrets_dir, tls_port, tls)


def _path_with_sbin() -> str:
    """PATH with the directories where Debian puts mosquitto_passwd and mosquitto."""
    return os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/usr/bin"])


@dataclass
class Session:
    """One MQTT 5 client of a test, with every message, SUBACK and PUBACK it got kept.

    ``connect`` returns the broker's CONNACK reason; a refused session disconnects at once, so
    that paho does not keep retrying.
    """

    broker: SecureBroker
    username: str | None
    password: str | None = None
    messages: list[tuple[str, bytes, bool]] = field(default_factory=list)
    acks: dict[int, ReasonCode] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        name = self.username or "anonymous"
        self.client = mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2,
                                  client_id=f"test-{name}-{uuid.uuid4().hex[:8]}",
                                  protocol=mqtt.MQTTv5)
        self._connack = threading.Event()
        self._reason: ReasonCode | None = None
        self._changed = threading.Condition(self.lock)
        self.client.on_connect = self._on_connect
        self.client.on_message = self._on_message
        self.client.on_publish = self._on_publish
        self.client.on_subscribe = self._on_subscribe
        if self.username is not None:
            self.client.username_pw_set(self.username, self.password)

    def _on_connect(self, client: mqtt.Client, userdata: object, flags: object,
                    reason: ReasonCode, properties: object) -> None:
        self._reason = reason
        if reason.is_failure:
            client.disconnect()  # ends the network loop instead of retrying
        self._connack.set()

    def _on_message(self, client: mqtt.Client, userdata: object,
                    message: mqtt.MQTTMessage) -> None:
        with self._changed:
            self.messages.append((message.topic, bytes(message.payload), bool(message.retain)))
            self._changed.notify_all()

    def _on_publish(self, client: mqtt.Client, userdata: object, mid: int, reason: ReasonCode,
                    properties: object) -> None:
        with self._changed:
            self.acks[mid] = reason
            self._changed.notify_all()

    def _on_subscribe(self, client: mqtt.Client, userdata: object, mid: int,
                      reasons: list[ReasonCode], properties: object) -> None:
        with self._changed:
            self.acks[mid] = reasons[0]
            self._changed.notify_all()

    def connect(self, *, will: tuple[str, bytes] | None = None) -> ReasonCode:
        if will is not None:
            self.client.will_set(will[0], will[1], qos=1, retain=True)
        self.client.connect(self.broker.host, self.broker.port, keepalive=30)
        self.client.loop_start()
        if not self._connack.wait(5.0):
            raise AssertionError(f"{self.username}: no CONNACK within 5 s")
        assert self._reason is not None
        return self._reason

    def _wait_ack(self, mid: int) -> ReasonCode:
        with self._changed:
            if not self._changed.wait_for(lambda: mid in self.acks, timeout=5.0):
                raise AssertionError(f"{self.username}: no acknowledgement of message {mid}")
            return self.acks[mid]

    def subscribe(self, topic: str) -> ReasonCode:
        result, mid = self.client.subscribe(topic, qos=1)
        assert result == mqtt.MQTT_ERR_SUCCESS and mid is not None
        return self._wait_ack(mid)

    def publish(self, topic: str, payload: bytes, *, retain: bool = False,
                properties: Properties | None = None) -> ReasonCode:
        """A QoS 1 publish; the broker's PUBACK reason (135: not authorized)."""
        info = self.client.publish(topic, payload, qos=1, retain=retain, properties=properties)
        return self._wait_ack(info.mid)

    def wait_for_message(self, topic: str, timeout_s: float = 5.0) -> bytes:
        with self._changed:
            found = self._changed.wait_for(
                lambda: any(t == topic for t, _, _ in self.messages), timeout=timeout_s)
            if not found:
                raise AssertionError(f"{self.username}: nothing on {topic} in {timeout_s} s")
            return next(p for t, p, _ in self.messages if t == topic)

    def received(self) -> list[tuple[str, bytes, bool]]:
        with self.lock:
            return list(self.messages)

    def close(self) -> None:
        self.client.disconnect()  # first, so that the network loop ends at once
        self.client.loop_stop()
        # paho closes its internal socket pair only when the client is freed: break the
        # reference cycle through the callbacks so that this happens now, not in the collector
        self.client.on_connect = self.client.on_message = None
        self.client.on_publish = self.client.on_subscribe = None
