"""The time conventions every part shares: the 20-minute base period and UTC text.

All times are UTC epoch seconds (``time_s``); text is ISO 8601 with a ``Z``
(``2026-07-01T12:00:00Z``), whole seconds, rounded down. Text without a UTC offset (or a bare
date) is read as UTC; ``parse_iso`` says which timestamps had none, so that the readers of data
files can warn (a logger writing local time would shift every row by its zone's offset).
"""

from __future__ import annotations

import logging
import math
from datetime import UTC, datetime

from models.errors import DataError

log = logging.getLogger(__name__)

BASE_PERIOD_S = 1200
"""The base period: the 20-minute grid of the features, the control cycle and the valve's PWM."""

SECONDS_PER_DAY = 86400


def format_utc(time_s: float) -> str:
    """ISO 8601 UTC with a ``Z``, whole seconds (rounded down): ``2026-07-01T12:00:00Z``."""
    return datetime.fromtimestamp(math.floor(time_s), tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def parse_iso(text: str) -> tuple[float, bool]:
    """(UTC epoch seconds, True if the text had no UTC offset and was read as UTC).

    Raises DataError when ``text`` is not an ISO 8601 date or date-time.
    """
    try:
        stamp = datetime.fromisoformat(text.strip())
    except ValueError as exc:
        raise DataError(f"not an ISO 8601 timestamp: {text!r}") from exc
    naive = stamp.tzinfo is None
    if naive:
        stamp = stamp.replace(tzinfo=UTC)
    return stamp.timestamp(), naive


def parse_utc(text: str) -> int:
    """UTC epoch seconds (whole, rounded down) of an ISO 8601 date or date-time.

    Without a UTC offset the text is read as UTC (see the module docstring).
    """
    return math.floor(parse_iso(text)[0])


def warn_naive(source: str, count: int, first_line: int, first_text: str) -> None:
    """Log, once per file, that ``count`` timestamps had no UTC offset and were read as UTC."""
    if count:
        log.warning(
            "%s: %d timestamp(s) without a UTC offset (first on line %d: %r) read as UTC; "
            "write them with 'Z' or an offset such as +01:00 if they are local time",
            source, count, first_line, first_text.strip(),
        )  # fmt: skip
