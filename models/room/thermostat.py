"""The thermostat: the room's standard operation, the controller's fallback and the baseline.

:class:`Thermostat` follows the band's edges, on/off with hysteresis. Cooling: open at
``upper - open_margin_k`` or above, close at ``upper - open_margin_k - hysteresis_k`` or below;
heating: open at ``lower + open_margin_k`` or below, close at ``lower + open_margin_k +
hysteresis_k`` or above. In between, and on a missing reading (NaN), it keeps its state.

:class:`FixedSetpointThermostat` is a typical site's: one setpoint all day, cooling open at
``setpoint + hysteresis_k / 2`` or above and closed at ``setpoint - hysteresis_k / 2`` or below,
heating mirrored; by default the middle of the band's narrowest hour (22.5 C for 22 to 23 C).
"""

from __future__ import annotations

import math
from typing import Literal

from models.control.comfort import ComfortBand
from models.errors import ConfigError

SupplyMode = Literal["cooling", "heating"]


class Thermostat:
    """The room's standard operation: an on/off valve with hysteresis on comfort-band setpoints.

    It knows nothing of the room but the temperature it reads, the time and the supply mode.
    band : setpoints (module docstring); mode : "cooling" or "heating", unless ``step`` is told
    otherwise (a change-over signal); open_margin_k, hysteresis_k : K.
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


class FixedSetpointThermostat(Thermostat):
    """One setpoint all day (see the module docstring); the same ``step`` as :class:`Thermostat`.

    band : the band whose narrowest hour sets the default setpoint; setpoint_c : C, or None for
    that default; hysteresis_k : K, the width of the dead band around the setpoint.
    """

    def __init__(
        self,
        band: ComfortBand | None = None,
        *,
        setpoint_c: float | None = None,
        mode: SupplyMode = "cooling",
        hysteresis_k: float = 0.5,
    ) -> None:
        super().__init__(band, mode=mode, open_margin_k=0.0, hysteresis_k=hysteresis_k)
        if setpoint_c is None:
            b = self.band
            setpoint_c = 0.5 * (b.lower_c + min(b.upper_day_c, b.upper_night_c))
        if not (math.isfinite(setpoint_c) and -20.0 <= setpoint_c <= 40.0):
            raise ConfigError(f"thermostat: setpoint_c must be in [-20, 40] C, got "
                              f"{setpoint_c!r}")
        self.setpoint_c = float(setpoint_c)

    def thresholds(
        self, time_s: float, supply_mode: SupplyMode | None = None
    ) -> tuple[float, float]:
        """(open_at_c, close_at_c), the same at every ``time_s``."""
        half = 0.5 * self.hysteresis_k
        if (supply_mode or self.mode) == "cooling":
            return self.setpoint_c + half, self.setpoint_c - half
        return self.setpoint_c - half, self.setpoint_c + half
