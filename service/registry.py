"""Versioned model artifacts on the volume, each with its validation report.

Layout: ``<root>/<room>/<version>/`` holds the version's artifacts (``model-<step>min.json``,
``models.icnn.artifact``) and ``report.json``: the form, when and from which data it was
trained, the gate's figures for every artifact (``models.icnn.gate``) and the verdict. A
version is written to a temporary folder and renamed into place, so a reader sees it whole or
not at all; it is never changed afterwards. Which version acts is the room's lifecycle
(``service.lifecycle``), kept in the store, not here. A version name is
``<UTC time>-<form>[-<n>]``, e.g. ``20210117T000000Z-armax``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from models.errors import ConfigError
from models.files import read_bounded

VERSION_PATTERN = re.compile(r"^[0-9]{8}T[0-9]{6}Z-[a-z0-9-]{1,40}$")
ROOM_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
REPORT = "report.json"
MAX_REPORT_BYTES = 1 << 20


@dataclass(frozen=True)
class Version:
    """One stored version: its name, form, whether the gate accepted it and why, its artifact
    files and its whole report."""

    name: str
    form: str
    created_s: int
    accepted: bool
    reason: str
    paths: tuple[Path, ...]
    report: dict[str, Any]


def check_version(name: str) -> str:
    """``name`` if it is a version name, else ConfigError (it is read from requests too)."""
    if not isinstance(name, str) or not VERSION_PATTERN.fullmatch(name):
        raise ConfigError(f"not a model version: {name!r}")
    return name


class Registry:
    """The versions of every room under ``root``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def _room_dir(self, room: str) -> Path:
        if not ROOM_PATTERN.fullmatch(room):
            raise ConfigError(f"not a room name: {room!r}")
        return self.root / room

    def write(self, room: str, form: str, created_s: int, artifacts: Mapping[str, Path],
              report: dict[str, Any]) -> Version:
        """Store a new version: the artifact files (``{file name: source path}``, copied) and
        the report (``form``, ``created_s``, ``accepted`` and ``reason`` are set here)."""
        stamp = datetime.fromtimestamp(created_s, UTC).strftime("%Y%m%dT%H%M%SZ")
        base = f"{stamp}-{form}"
        room_dir = self._room_dir(room)
        room_dir.mkdir(parents=True, exist_ok=True)
        name, n = base, 1
        while (room_dir / name).exists():
            n += 1
            name = f"{base}-{n}"
        check_version(name)
        doc = {**report, "version": name, "room": room, "form": form,
               "created_s": int(created_s),
               "artifacts": sorted(artifacts)}
        for key in ("accepted", "reason"):
            if key not in doc:
                raise ValueError(f"registry: the report needs {key!r}")
        tmp = Path(tempfile.mkdtemp(prefix=".incoming-", dir=room_dir))
        try:
            for file_name, source in artifacts.items():
                if "/" in file_name or not file_name.endswith(".json"):
                    raise ValueError(f"registry: bad artifact name {file_name!r}")
                shutil.copyfile(source, tmp / file_name)
            (tmp / REPORT).write_text(json.dumps(doc, indent=2, sort_keys=True,
                                                 allow_nan=False) + "\n", encoding="utf-8")
            os.replace(tmp, room_dir / name)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return self.get(room, name)

    def get(self, room: str, name: str) -> Version:
        """The stored version ``name`` of ``room``; ConfigError if there is none or its report
        cannot be read."""
        folder = self._room_dir(room) / check_version(name)
        try:
            doc = json.loads(read_bounded(folder / REPORT, MAX_REPORT_BYTES))
            artifacts = doc["artifacts"]
            version = Version(name, str(doc["form"]), int(doc["created_s"]),
                              doc["accepted"] is True, str(doc["reason"]),
                              tuple(folder / str(a) for a in artifacts), doc)
        except FileNotFoundError:
            raise ConfigError(f"room {room}: no model version {name}") from None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"room {room}: model version {name}: unreadable report "
                              f"({type(exc).__name__}: {exc})"[:300]) from None
        return version

    def versions(self, room: str) -> list[Version]:
        """Every readable version of ``room``, oldest first (unreadable ones are left out)."""
        folder = self._room_dir(room)
        if not folder.is_dir():
            return []
        out = []
        for entry in sorted(folder.iterdir()):
            if VERSION_PATTERN.fullmatch(entry.name):
                try:
                    out.append(self.get(room, entry.name))
                except ConfigError:
                    continue
        return sorted(out, key=lambda v: (v.created_s, v.name))


def summary(versions: Sequence[Version], live: str | None, candidate: str | None
            ) -> list[dict[str, Any]]:
    """The rows of ``models list``: name, form, verdict, gate figures and role."""
    rows = []
    for v in versions:
        role = "live" if v.name == live else "candidate" if v.name == candidate else ""
        rows.append({"version": v.name, "form": v.form, "created_s": v.created_s,
                     "accepted": v.accepted, "reason": v.reason, "role": role,
                     "gate": v.report.get("gate", []), "data": v.report.get("data")})
    return rows
