"""The thermostat: the room's standard operation, the controller's fallback and the baseline.

Thermostat: the room's standard operation, on/off with hysteresis on setpoints from the comfort
band. Cooling: open at ``upper - open_margin_k`` or above, close at ``upper - open_margin_k -
hysteresis_k`` or below. Heating: open at ``lower + open_margin_k`` or below, close at ``lower +
open_margin_k + hysteresis_k`` or above. In between it keeps its state; a missing reading (NaN)
keeps it too.
"""

from __future__ import annotations

import math
from typing import Literal, Protocol

from models.control.comfort import ComfortBand
from models.errors import ConfigError

SupplyMode = Literal["cooling", "heating"]


class ValveController(Protocol):
    """The role of the thermostat (and of the controller's fallback)."""

    def step(self, room_temperature_c: float, time_s: int) -> float: ...


class Thermostat:
    """The room's standard operation: an on/off valve with hysteresis on comfort-band setpoints.

    The same object serves as the controller's fallback and as the closed-loop baseline, so it
    knows nothing of the room but the temperature it reads, the time and the supply mode.

    Parameters
    ----------
    band : ComfortBand
        Setpoints (see the module docstring for the rule).
    mode : {"cooling", "heating"}
        Supply mode unless ``step`` is told otherwise (a change-over signal).
    open_margin_k, hysteresis_k : float, K
    """

    def __init__(
        self,
        band: ComfortBand | None = None,
        *,
        mode: SupplyMode = "cooling",
        open_margin_k: float = 0.5,
        hysteresis_k: float = 0.5,
    ) -> None:
        if mode not in ("cooling", "heating"):
            raise ConfigError(f"thermostat: mode must be cooling or heating, got {mode!r}")
        for key, value in (("open_margin_k", open_margin_k), ("hysteresis_k", hysteresis_k)):
            if not (math.isfinite(value) and 0.0 <= value <= 5.0):
                raise ConfigError(f"thermostat: {key} must be in [0, 5] K, got {value!r}")
        self.band = band or ComfortBand()
        self.mode: SupplyMode = mode
        self.open_margin_k = float(open_margin_k)
        self.hysteresis_k = float(hysteresis_k)
        self._open = False
        self._last_mode: SupplyMode = mode
        self._block_start_s = -(1 << 62)
        self._lower: list[float] = []
        self._upper: list[float] = []

    @property
    def is_open(self) -> bool:
        return self._open

    def bounds(self, time_s: float) -> tuple[float, float]:
        """(lower, upper) comfort bounds in C at ``time_s``; cached a day at a time."""
        if time_s % 60 == 0:
            i = int(time_s - self._block_start_s) // 60
            if not 0 <= i < len(self._lower):
                self._block_start_s = int(time_s)
                times = [time_s + 60.0 * k for k in range(1440)]
                lower, upper = self.band.bounds(times)
                self._lower, self._upper = lower.tolist(), upper.tolist()
                i = 0
            return self._lower[i], self._upper[i]
        lower, upper = self.band.bounds(time_s)
        return float(lower), float(upper)

    def thresholds(
        self, time_s: float, supply_mode: SupplyMode | None = None
    ) -> tuple[float, float]:
        """(open_at_c, close_at_c) at ``time_s``."""
        lower, upper = self.bounds(time_s)
        if (supply_mode or self.mode) == "cooling":
            open_at = upper - self.open_margin_k
            return open_at, open_at - self.hysteresis_k
        open_at = lower + self.open_margin_k
        return open_at, open_at + self.hysteresis_k

    def step(
        self, room_temperature_c: float, time_s: float, *, supply_mode: SupplyMode | None = None
    ) -> float:
        """Valve position for the coming interval: 1.0 open, 0.0 closed.

        ``supply_mode`` overrides the constructed mode (a change-over signal); a change closes
        the valve first.
        """
        mode = supply_mode or self.mode
        if mode != self._last_mode:
            self._open = False
            self._last_mode = mode
        t = room_temperature_c
        if t == t:  # not NaN: a missing reading keeps the state
            open_at, close_at = self.thresholds(time_s, mode)
            if mode == "cooling":
                if t >= open_at:
                    self._open = True
                elif t <= close_at:
                    self._open = False
            elif t <= open_at:
                self._open = True
            elif t >= close_at:
                self._open = False
        return 1.0 if self._open else 0.0
