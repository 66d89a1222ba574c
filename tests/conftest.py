"""Shared fixtures: a real mosquitto broker on a free local port."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest


@dataclass(frozen=True)
class Broker:
    host: str
    port: int


def _mosquitto_binary() -> str | None:
    found = shutil.which("mosquitto")
    if found:
        return found
    fallback = Path("/usr/sbin/mosquitto")
    return str(fallback) if fallback.is_file() and os.access(fallback, os.X_OK) else None


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


@pytest.fixture(scope="session")
def model_pair(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """A 20-minute and a 180-minute picnn-mpc for the whole session (trained once, ~15 s)."""
    from service_harness import train_model_pair

    return train_model_pair(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="session")
def mosquitto_broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Broker]:
    """A mosquitto on 127.0.0.1 for the whole session (anonymous, no persistence).

    Tests share it, so each should use its own base topic.
    """
    binary = _mosquitto_binary()
    if binary is None:
        pytest.skip("the mosquitto binary is not installed")
    host = "127.0.0.1"
    port = _free_port(host)
    workdir = tmp_path_factory.mktemp("mosquitto")
    config = workdir / "mosquitto.conf"
    config.write_text(
        f"listener {port} {host}\nallow_anonymous true\npersistence false\n"
        "log_dest stderr\nlog_type error\nlog_type warning\n",
        encoding="utf-8",
    )
    log_file = (workdir / "mosquitto.log").open("wb")
    process = subprocess.Popen(
        [binary, "-c", str(config)], stdout=log_file, stderr=subprocess.STDOUT, cwd=workdir
    )
    try:
        deadline = time.monotonic() + 10.0
        while not _accepts(host, port):
            if process.poll() is not None:
                log_file.flush()
                output = (workdir / "mosquitto.log").read_text(errors="replace")
                pytest.fail(f"mosquitto exited with {process.returncode}: {output}")
            if time.monotonic() > deadline:
                pytest.fail("mosquitto did not accept connections within 10 s")
            time.sleep(0.05)
        yield Broker(host, port)
    finally:
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=5)
        log_file.close()
