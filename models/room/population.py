"""A population of rooms across the documented parameter ranges and several climates.

Claims that must hold in general (the exact solver's optimality, its speed) are shown on rooms
like these. ``draw_rooms(n, seed)`` spreads each factor of :data:`FACTORS` (ranges inside those
``RoomParameters`` accepts; log scale where a range spans decades) over ``n`` rooms by a Latin
hypercube: each range is cut into ``n`` strata, each stratum is used by one room, and the strata
are paired at random. Every fourth room, and every room of the Payerne climate (one June of
data), has panels that only cool (``mode = "cooling"``); the others change over by season
(``"auto"``). Climates rotate over the synthetic generator, the Basel typical year and Payerne
June 2016. ``substeps`` is the fewest that keep the explicit integration stable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from models.room.plant import STEP_S, RoomMode, RoomParameters

Climate = Literal["synthetic", "basel", "payerne"]

#: factor -> (low, high, log scale)
FACTORS: dict[str, tuple[float, float, bool]] = {
    "air_capacity_j_k": (6e4, 1e6, True),
    "mass_capacity_j_k": (5e5, 2e7, True),
    "air_to_mass_w_k": (40.0, 400.0, True),
    "mass_to_outside_w_k": (0.3, 10.0, True),
    "air_to_outside_w_k": (4.0, 60.0, True),
    "solar_aperture_m2": (0.2, 3.0, False),
    "air_to_neighbor_w_k": (2.0, 250.0, True),
    "panel_conductance_w_k": (25.0, 400.0, True),
    "internal_gain_w": (30.0, 250.0, False),
}
CLIMATES: tuple[Climate, ...] = ("synthetic", "basel", "payerne")
#: The reference weather files, relative to the weather folder.
WEATHER_FILES: dict[Climate, str] = {
    "basel": "basel_typical_year_1h.csv",
    "payerne": "payerne_bsrn_2016-06_1min.csv",
}


@dataclass(frozen=True)
class PopulationRoom:
    """One room of the population: its parameters, climate and the data period to simulate.

    start : first day of the data (ISO date), days : its length
    """

    name: str
    params: RoomParameters
    climate: Climate
    seed: int
    start: str
    days: float

    def weather_path(self, weather_dir: str | Path) -> Path | None:
        """The weather file of the climate (None: synthetic weather of the room's seed)."""
        name = WEATHER_FILES.get(self.climate)
        return None if name is None else Path(weather_dir) / name

    def describe(self) -> dict[str, object]:
        values = {key: getattr(self.params, key) for key in FACTORS}
        return {
            "name": self.name,
            "climate": self.climate,
            "mode": self.params.mode,
            "seed": self.seed,
            "start": self.start,
            "days": self.days,
            **values,
        }


def stable_substeps(values: dict[str, float]) -> int:
    """Fewest sub-steps per minute that keep every node's explicit Euler step stable."""
    default = RoomParameters()
    air_c = values["air_capacity_j_k"]
    air_g = (values["air_to_outside_w_k"] + values["air_to_mass_w_k"]
             + values["air_to_neighbor_w_k"] + values["panel_conductance_w_k"])  # fmt: skip
    mass_g = values["air_to_mass_w_k"] + values["mass_to_outside_w_k"]
    neighbor_g = (values["air_to_neighbor_w_k"] + default.neighbor_to_outside_w_k
                  + default.neighbor_conditioning_w_k)  # fmt: skip
    ratios = (
        air_g / air_c,
        mass_g / values["mass_capacity_j_k"],
        neighbor_g / default.neighbor_capacity_j_k,
    )
    return max(4, math.ceil(STEP_S * max(ratios) * 1.25))


def draw_rooms(n: int, seed: int = 0, full_year_days: float = 365.0) -> list[PopulationRoom]:
    """``n`` rooms over the population ranges (see the module docstring)."""
    if n < 1:
        raise ValueError(f"a population needs at least one room, got {n}")
    rng = np.random.default_rng(seed)
    strata = {key: rng.permutation(n) for key in FACTORS}
    rooms = []
    for i in range(n):
        values: dict[str, float] = {}
        for key, (low, high, log_scale) in FACTORS.items():
            position = (strata[key][i] + rng.uniform()) / n  # inside the room's stratum
            if log_scale:
                values[key] = float(low * (high / low) ** position)
            else:
                values[key] = float(low + (high - low) * position)
        climate = CLIMATES[i % len(CLIMATES)]
        mode: RoomMode = "cooling" if (i % 4 == 3 or climate == "payerne") else "auto"
        params = RoomParameters.from_mapping(
            {**values, "substeps": stable_substeps(values), "mode": mode}, source=f"room {i}"
        )
        if climate == "payerne":
            start, days = "2016-06-01", 29.0
        else:
            start, days = "2021-01-01", full_year_days
        rooms.append(PopulationRoom(f"room{i:02d}", params, climate, seed * 1000 + i, start, days))
    return rooms
