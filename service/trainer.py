"""The site's training jobs: ``icnn-mpc commission`` in a process of its own, one at a time.

:meth:`TrainingJobs.start_due` (every cycle) starts a job for the first commissioned room that
is due (:meth:`service.controller.RoomController.training_due`), with the readings up to the
site's clock; :meth:`TrainingJobs.collect` (every minute) collects a finished one: its printed
JSON goes to the room's lifecycle
(:meth:`~service.controller.RoomController.training_finished`). The job runs niced, under
limits on CPU time and address space, and is stopped after ``timeout_s`` of wall time; a job
that fails, is stopped or prints no result counts as failed, with its last lines of stderr
logged. ``serve`` itself never imports what training needs: the job is another interpreter.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

from models.timebase import format_utc
from service.config import RoomSettings, TrainingSettings

log = logging.getLogger(__name__)

#: the job's printed result is read up to this size
MAX_RESULT_BYTES = 1 << 20
#: of a failed job's stderr, the last this many bytes are read (its last lines are logged)
STDERR_TAIL_BYTES = 2000


class TrainableRoom(Protocol):
    name: str
    settings: RoomSettings

    def training_due(self, now_s: float) -> bool: ...

    def training_finished(self, result: dict[str, Any] | None, failure: str | None,
                          now_s: float) -> None: ...

    def live_version(self) -> str | None: ...


@dataclass
class _Job:
    room: str
    process: subprocess.Popen[bytes]
    started_wall_s: float
    stdout: IO[bytes]
    stderr: IO[bytes]


def _limits(settings: TrainingSettings) -> Callable[[], None]:
    """What the child sets before it runs: its niceness and its resource limits."""
    def apply() -> None:
        import resource

        os.nice(settings.nice)
        resource.setrlimit(resource.RLIMIT_CPU, (settings.cpu_seconds, settings.cpu_seconds))
        memory = settings.memory_mib * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
    return apply


class TrainingJobs:
    """At most one training job of the site at a time (module docstring)."""

    def __init__(self, settings: TrainingSettings, store_path: Path, registry_root: Path,
                 python: str = sys.executable) -> None:
        self.settings = settings
        self.store_path = store_path
        self.registry_root = registry_root
        self.python = python
        self._job: _Job | None = None
        #: jobs started and finished since start, by outcome
        self.started = 0
        self.failed = 0

    @property
    def running(self) -> str | None:
        """The room whose job runs now, or None."""
        return None if self._job is None else self._job.room

    def argv(self, room: RoomSettings, now_s: float, live: str | None) -> list[str]:
        c = room.commissioning
        argv = [self.python, "-m", "service.cli", "commission", "--store", str(self.store_path),
                "--room", room.name, "--registry", str(self.registry_root),
                "--until", format_utc(now_s), "--holdout-days", f"{c.holdout_days:g}",
                "--min-days", f"{c.min_days:g}", "--forms", ",".join(c.forms)]
        if live is not None:
            argv += ["--current", live]
        return argv

    def collect(self, rooms: Mapping[str, TrainableRoom], now_s: float) -> None:
        """Collect the running job if it has finished (or stop it past its timeout)."""
        if self._job is not None:
            self._collect(rooms, now_s)

    def start_due(self, rooms: Mapping[str, TrainableRoom], now_s: float) -> None:
        """Start a job for the first room that is due, unless one runs (called at a cycle:
        the data a job needs grow by a row a cycle)."""
        if self._job is not None:
            return
        for room in rooms.values():
            if room.training_due(now_s):
                self._start(room, now_s)
                return

    def run_blocking(self, room: TrainableRoom, now_s: float) -> None:
        """Run the room's job now and wait for it (a backtest's clock stands still meanwhile)."""
        self._start(room, now_s)
        job = self._job
        if job is None:
            return
        try:
            job.process.wait(timeout=self.settings.timeout_s)
        except subprocess.TimeoutExpired:
            pass
        self._collect({room.name: room}, now_s, force=True)

    def _start(self, room: TrainableRoom, now_s: float) -> None:
        argv = self.argv(room.settings, now_s, room.live_version())
        stdout = tempfile.TemporaryFile()
        stderr = tempfile.TemporaryFile()
        env = {k: v for k, v in os.environ.items() if not k.startswith("ICNN_MPC_")}
        env["OMP_NUM_THREADS"] = env.get("OMP_NUM_THREADS", "1")
        try:
            process = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=stdout,
                                       stderr=stderr, env=env, cwd=os.getcwd(),
                                       preexec_fn=_limits(self.settings))
        except OSError as exc:
            stdout.close()
            stderr.close()
            self.failed += 1
            room.training_finished(None, f"could not start: {exc}", now_s)
            return
        self.started += 1
        self._job = _Job(room.name, process, time.monotonic(), stdout, stderr)
        log.info("room %s: training job started (pid %d, data until %s)", room.name,
                 process.pid, format_utc(now_s))

    def _collect(self, rooms: Mapping[str, TrainableRoom], now_s: float,
                 force: bool = False) -> None:
        job = self._job
        assert job is not None
        code = job.process.poll()
        if code is None:
            if not force and time.monotonic() - job.started_wall_s <= self.settings.timeout_s:
                return
            job.process.kill()
            code = job.process.wait()
            failure: str | None = f"stopped after {self.settings.timeout_s:g} s"
        else:
            failure = None if code == 0 else f"exit status {code}"
        result = None
        job.stdout.seek(0)
        text = job.stdout.read(MAX_RESULT_BYTES)
        size = job.stderr.seek(0, os.SEEK_END)  # the end of a log of any length, read bounded
        job.stderr.seek(max(0, size - STDERR_TAIL_BYTES))
        text_tail = job.stderr.read(STDERR_TAIL_BYTES).decode("utf-8", "replace")
        tail = text_tail.strip().splitlines()[-5:]
        job.stdout.close()
        job.stderr.close()
        self._job = None
        if failure is None:
            try:
                parsed = json.loads(text.decode("utf-8").strip().splitlines()[-1])
                result = parsed if isinstance(parsed, dict) else None
            except (ValueError, IndexError, UnicodeDecodeError):
                result = None
            if result is None:
                failure = "no result printed"
        if failure is not None:
            self.failed += 1
            log.error("room %s: training job failed (%s): %s", job.room, failure,
                      " | ".join(tail))
            failure = f"{failure}: {tail[-1]}"[:300] if tail else failure
        else:
            log.info("room %s: training job done: chosen %s", job.room,
                     None if result is None else result.get("chosen"))
        room = rooms.get(job.room)
        if room is not None:
            room.training_finished(result, failure, now_s)

    def stop(self) -> None:
        """Stop a running job (at shutdown) and wait for it."""
        job = self._job
        if job is None:
            return
        job.process.kill()
        job.process.wait()
        job.stdout.close()
        job.stderr.close()
        self._job = None
