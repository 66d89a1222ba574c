"""The time conventions every part shares: the 20-minute base period and UTC text.

All times inside icnn-mpc are UTC epoch seconds (``time_s``); text is ISO 8601 with a ``Z``
(``2026-07-01T12:00:00Z``), whole seconds, rounded down.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

from models.errors import DataError

BASE_PERIOD_S = 1200
"""The base period: the 20-minute grid of the features, the control cycle and the valve's PWM."""

SECONDS_PER_DAY = 86400


def format_utc(time_s: float) -> str:
    """ISO 8601 UTC with a ``Z``, whole seconds (rounded down): ``2026-07-01T12:00:00Z``."""
    return datetime.fromtimestamp(math.floor(time_s), tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def parse_utc(text: str) -> int:
    """UTC epoch seconds of an ISO 8601 date or date-time; a naive value is taken as UTC."""
    try:
        stamp = datetime.fromisoformat(text.strip())
    except ValueError as exc:
        raise DataError(f"not an ISO 8601 timestamp: {text!r}") from exc
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=UTC)
    return math.floor(stamp.timestamp())
