"""A mosquitto of a test's own on 127.0.0.1: started from a configuration file the caller wrote,
waited for until every listener takes connections, stopped by its process id.

:func:`running_mosquitto` runs one for a ``with`` block; :class:`Mosquitto` is an anonymous
broker that a test may stop and start again on the same port. The free ports, the listening
check and the stop by process id are the demo's own (``service.cli.demo``), which starts its
broker the same way.
"""

from __future__ import annotations

import os
import pwd
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Protocol

from service.cli import CommandError, demo
from service.cli.demo import accepts, free_port, stop_process
from service_harness import wait_for

HOST = "127.0.0.1"
#: wall seconds a broker gets to take connections after its start
START_TIMEOUT_S = 10.0
#: wall seconds a broker gets to exit after SIGTERM before SIGKILL
STOP_GRACE_S = 5.0


class BrokerAddress(Protocol):
    """Where a test's broker listens (the ``mosquitto_broker`` fixture's, or a
    :class:`Mosquitto`)."""

    @property
    def host(self) -> str: ...

    @property
    def port(self) -> int: ...


def mosquitto_binary() -> str:
    """The mosquitto program (found as the demo finds it); skips the test without one."""
    try:
        return demo.mosquitto_binary()
    except CommandError:
        import pytest

        pytest.skip("the mosquitto binary is not installed")


def have_mosquitto() -> bool:
    """Whether the mosquitto program is installed (for a test's skip mark)."""
    try:
        demo.mosquitto_binary()
    except CommandError:
        return False
    return True


def start_mosquitto(config: Path, ports: Sequence[int]) -> subprocess.Popen[bytes]:
    """``mosquitto -c config`` as a child of the test, in the configuration's folder, its output
    appended to ``mosquitto.log`` there. Returns once each of ``ports`` takes a connection on
    127.0.0.1; raises AssertionError with the log's end where mosquitto exits first or does not
    listen within :data:`START_TIMEOUT_S` (then stopped)."""
    binary = mosquitto_binary()
    log_path = config.parent / "mosquitto.log"
    with log_path.open("ab") as log:
        proc = subprocess.Popen([binary, "-c", str(config)], stdout=log,
                                stderr=subprocess.STDOUT, cwd=config.parent)

    def listening() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"mosquitto exited with {proc.returncode}: "
                                 + log_path.read_text(errors="replace")[-2000:])
        return all(accepts(port) for port in ports)

    try:
        wait_for(listening, START_TIMEOUT_S,
                 "mosquitto on port " + ", ".join(str(port) for port in ports))
    except BaseException:
        stop_process(proc, STOP_GRACE_S, "mosquitto")
        raise
    return proc


@contextmanager
def running_mosquitto(config: Path, ports: Sequence[int]) -> Iterator[subprocess.Popen[bytes]]:
    """:func:`start_mosquitto` for the block, stopped by its process id at its end."""
    proc = start_mosquitto(config, ports)
    try:
        yield proc
    finally:
        stop_process(proc, STOP_GRACE_S, "mosquitto")


class Mosquitto:
    """An anonymous mosquitto of a test's own on 127.0.0.1:``port`` that can be stopped and
    started again on the same port; with ``persistence`` it keeps sessions, queued and retained
    messages across a restart (written on a clean stop). As a context manager it is stopped at
    the block's end.

    Started as root, mosquitto drops to the user named by ``user`` (by default "mosquitto"),
    which cannot write its persistence file into a test's private directory: the sessions were
    then silently lost at every restart. ``user`` is therefore the user running the tests (a
    non-root mosquitto ignores it), and :meth:`stop` checks that the file was written.
    """

    host = HOST

    def __init__(self, workdir: Path, port: int | None = None, persistence: bool = True) -> None:
        self.workdir = workdir
        self.port = port or free_port()
        self.persistence = persistence
        self.config = workdir / "mosquitto.conf"
        self.config.write_text(
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\n"
            f"user {pwd.getpwuid(os.getuid()).pw_name}\n"
            f"persistence {'true' if persistence else 'false'}\n"
            f"persistence_location {workdir}/\nautosave_interval 0\n"
            "max_queued_messages 100000\nlog_dest stderr\nlog_type error\n"
            "log_type warning\n", encoding="utf-8")
        self.proc: subprocess.Popen[bytes] | None = None
        self.start()

    def __enter__(self) -> Mosquitto:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self.proc = start_mosquitto(self.config, [self.port])

    def stop(self) -> None:
        """A clean stop (SIGTERM: sessions and messages are written to the persistence file)."""
        if self.proc is not None and self.proc.poll() is None:
            stop_process(self.proc, 10.0, "mosquitto")
            if self.persistence:
                assert (self.workdir / "mosquitto.db").is_file(), (
                    "mosquitto wrote no persistence file: "
                    + (self.workdir / "mosquitto.log").read_text(errors="replace")[-500:])
        self.proc = None
