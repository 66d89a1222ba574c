"""Reading a file with a bound: the service never reads more of an input file than it needs.

:func:`read_bounded` refuses what is not a regular file (``/dev/zero``, a FIFO, a directory) and
a file longer than its limit, before reading more than the limit.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

#: model artifacts: the largest of the project's networks is well under 1 MiB of JSON
MAX_ARTIFACT_BYTES = 64 * 1024 * 1024
#: small parameter files (a room's TOML or JSON)
MAX_PARAMETER_BYTES = 1024 * 1024
#: weather files: an hourly EPW year is about 1.6 MB
MAX_WEATHER_BYTES = 64 * 1024 * 1024
#: measurement tables: a year at one row per minute is about 40 MB
MAX_TABLE_BYTES = 1024 * 1024 * 1024


class FileTooLarge(ValueError):
    """The file is not a regular file, or longer than the limit; the message says which."""


def check_regular(path: str | Path, limit_bytes: int) -> None:
    """Raise :class:`FileTooLarge` unless ``path`` is a regular file of at most
    ``limit_bytes`` bytes; OSError where it cannot be looked at."""
    info = os.stat(path)
    if not stat.S_ISREG(info.st_mode):
        raise FileTooLarge("not a regular file")
    if info.st_size > limit_bytes:
        raise FileTooLarge(f"{info.st_size} bytes, more than the {limit_bytes} bytes allowed")


def read_bounded(path: str | Path, limit_bytes: int) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit_bytes`` of them.

    Raises :class:`FileTooLarge` (not a regular file, or longer than the limit, even if it grew
    while being read) and OSError as ``open`` does.
    """
    check_regular(path, limit_bytes)
    with open(path, "rb") as handle:
        data = handle.read(limit_bytes + 1)
    if len(data) > limit_bytes:
        raise FileTooLarge(f"more than the {limit_bytes} bytes allowed")
    return data
