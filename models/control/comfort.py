"""The comfort band: the room temperatures the occupants accept, as a function of local time.

Defaults are the paper's experiments: 22 C below at all times; 25 C above from 06:00 to 22:00
local time and 23 C above otherwise. One implementation serves the thermostat, the MPC
constraints and the closed-loop figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from functools import lru_cache
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.errors import ConfigError

#: How far inside the band the MPC plans unless a room says otherwise, K (see ``tightened``).
DEFAULT_PLANNING_MARGIN_K = 0.2


@lru_cache(maxsize=65536)
def _utc_offset_s(timezone: str, hour_key: int) -> float:
    """The UTC offset of ``timezone`` in the UTC hour starting at ``hour_key * 3600``, s."""
    local = datetime.fromtimestamp(hour_key * 3600.0, tz=UTC).astimezone(ZoneInfo(timezone))
    return local.utcoffset().total_seconds()  # type: ignore[union-attr]


@dataclass(frozen=True)
class ComfortBand:
    """Lower and upper room temperature bounds in C; the upper one steps at day and night.

    ``day_start_h`` and ``day_end_h`` are hours of local time in ``timezone`` (IANA name), so
    the band follows daylight saving time as the occupants do.
    """

    lower_c: float = 22.0
    upper_day_c: float = 25.0
    upper_night_c: float = 23.0
    day_start_h: float = 6.0
    day_end_h: float = 22.0
    timezone: str = "Europe/Zurich"

    def __post_init__(self) -> None:
        if not (self.lower_c < min(self.upper_day_c, self.upper_night_c)):
            raise ConfigError(
                f"comfort band: lower_c={self.lower_c} must be below both upper bounds "
                f"({self.upper_day_c}, {self.upper_night_c})"
            )
        if not (0.0 <= self.day_start_h < self.day_end_h <= 24.0):
            raise ConfigError(
                f"comfort band: expected 0 <= day_start_h < day_end_h <= 24, "
                f"got {self.day_start_h}, {self.day_end_h}"
            )
        try:
            ZoneInfo(self.timezone)
        except Exception as exc:
            raise ConfigError(f"comfort band: unknown timezone {self.timezone!r}") from exc

    def local_hour(self, time_s: ArrayLike) -> NDArray[np.float64]:
        """Hour of local time in [0, 24) for UTC epoch seconds ``time_s``, any shape."""
        t = np.asarray(time_s, dtype=np.float64)
        flat = t.ravel()
        # The UTC offset changes at most twice a year: look it up once per distinct hour.
        hour_keys = np.floor(flat / 3600.0)
        keys, inverse = np.unique(hour_keys, return_inverse=True)
        offsets = np.array([_utc_offset_s(self.timezone, int(k)) for k in keys])
        local_s = flat + offsets[inverse]
        hours: NDArray[np.float64] = (np.mod(local_s, 86400.0) / 3600.0).reshape(t.shape)
        return hours

    def tightened(self, margin_k: float) -> ComfortBand:
        """The band narrowed by ``margin_k`` (K, >= 0) on both sides: what a controller plans
        against to keep a margin for model error and the ripple within a period."""
        if not (math.isfinite(margin_k) and margin_k >= 0.0):
            raise ConfigError(f"comfort band: margin must be >= 0 K, got {margin_k!r}")
        return replace(self, lower_c=self.lower_c + margin_k,
                       upper_day_c=self.upper_day_c - margin_k,
                       upper_night_c=self.upper_night_c - margin_k)

    def bounds(self, time_s: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(lower_c, upper_c) at UTC epoch seconds ``time_s``; both arrays of its shape."""
        hour = self.local_hour(time_s)
        day = (hour >= self.day_start_h) & (hour < self.day_end_h)
        upper = np.where(day, self.upper_day_c, self.upper_night_c)
        lower = np.full_like(upper, self.lower_c)
        return lower, upper
