"""A population of simulated rooms in several climates, for the model benchmarks.

Room 0 is the project's room (the UMAR defaults of ``RoomParameters`` in the default synthetic
weather, as ``make quickstart`` simulates it). The others draw every physical parameter
log-uniformly within a factor ``SPREAD`` of the UMAR value (clipped to the ranges
``RoomParameters`` accepts); every other room has wind-opened blinds. Climates cycle through the
Swiss plateau (synthetic), a southern and an alpine synthetic climate, and Basel's typical year
(the shared weather file, when present).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.icnn.dataset import BaseGrid, MeasurementTable, to_base_grid
from models.room.disturbances import Disturbances
from models.room.plant import STEP_S, RoomParameters
from models.room.simdata import SimulationConfig, simulate
from models.timebase import parse_utc
from models.weather.files import read_weather
from models.weather.series import resample, weather_for_period
from models.weather.synthetic import SyntheticClimate, synthetic_weather

WEATHER_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "weather"
BASEL = "basel_typical_year_1h.csv"

#: parameter -> (low factor, high factor) around the UMAR value
SPREAD: dict[str, tuple[float, float]] = {
    "air_capacity_j_k": (0.5, 2.0),
    "mass_capacity_j_k": (0.4, 2.5),
    "air_to_outside_w_k": (0.5, 3.0),
    "air_to_mass_w_k": (0.5, 2.0),
    "mass_to_outside_w_k": (0.5, 5.0),
    "air_to_neighbor_w_k": (0.25, 1.5),
    "solar_aperture_m2": (0.5, 1.8),
    "internal_gain_w": (0.5, 2.0),
    "occupied_extra_gain_w": (0.0, 2.0),
    "panel_conductance_w_k": (0.6, 1.5),
}

CLIMATES: dict[str, SyntheticClimate | str] = {
    "plateau": SyntheticClimate(),
    "southern": SyntheticClimate(
        latitude_deg=46.0,
        longitude_deg=8.96,
        mean_temperature_c=12.5,
        seasonal_amplitude_k=9.0,
        daily_amplitude_k=6.5,
        mean_cloudiness=0.45,
    ),
    "alpine": SyntheticClimate(
        latitude_deg=46.8,
        longitude_deg=9.8,
        mean_temperature_c=4.5,
        seasonal_amplitude_k=10.0,
        daily_amplitude_k=6.0,
        mean_cloudiness=0.62,
    ),
    "basel-tmy": BASEL,
}


@dataclass(frozen=True)
class RoomCase:
    """One room of the population: its parameters, climate, disturbances and seed."""

    name: str
    params: RoomParameters
    climate: str
    blinds: bool
    seed: int

    def describe(self) -> dict[str, object]:
        spread = {k: getattr(self.params, k) for k in SPREAD}
        return {
            "name": self.name,
            "climate": self.climate,
            "blinds": self.blinds,
            "seed": self.seed,
            **spread,
        }


def _draw(rng: np.random.Generator) -> RoomParameters:
    defaults = RoomParameters()
    values: dict[str, float] = {}
    for key, (lo, hi) in SPREAD.items():
        base = getattr(defaults, key)
        if lo == 0.0:
            factor = rng.uniform(lo, hi)
        else:
            factor = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        f = next(x for x in dataclasses.fields(RoomParameters) if x.name == key)
        low, high = f.metadata["range"]
        values[key] = float(np.clip(base * factor, low, high))
    params = dataclasses.replace(defaults, **values, substeps=600)
    # the fewest sub-steps explicit Euler allows (the check in RoomParameters)
    needed = 4
    for node_c, node_g in (
        (
            params.air_capacity_j_k,
            params.air_to_outside_w_k
            + params.air_to_mass_w_k
            + params.air_to_neighbor_w_k
            + params.panel_conductance_w_k,
        ),
        (params.mass_capacity_j_k, params.air_to_mass_w_k + params.mass_to_outside_w_k),
    ):
        needed = max(needed, math.ceil(STEP_S * node_g / node_c) + 1)
    return dataclasses.replace(params, substeps=needed)


def population(n: int, seed: int = 0) -> list[RoomCase]:
    """Room 0 (the project's room) and ``n - 1`` drawn rooms."""
    rng = np.random.default_rng(seed)
    climates = [c for c in CLIMATES if c != "basel-tmy" or (WEATHER_DIR / BASEL).exists()]
    rooms = [RoomCase("room-0 (project)", RoomParameters(), "plateau", False, 1)]
    for k in range(1, n):
        rooms.append(
            RoomCase(f"room-{k}", _draw(rng), climates[k % len(climates)], k % 2 == 1, 100 + k)
        )
    return rooms


def solver_population(n: int, seed: int = 0) -> list[RoomCase]:
    """The first ``n`` rooms of ``models.room.population`` (the solver benchmarks' Latin
    hypercube over wider ranges) that have a year of data: its Payerne rooms hold one June only,
    too little for twelve monthly folds, and are skipped."""
    from models.room.population import draw_rooms

    out = []
    for room in draw_rooms(3 * n, seed):
        if room.climate == "payerne":
            continue
        climate = "plateau" if room.climate == "synthetic" else "basel-tmy"
        out.append(RoomCase(f"lhs-{room.name}", room.params, climate, False, room.seed))
        if len(out) == n:
            break
    return out


def simulate_room(case: RoomCase, days: int = 365, start: str = "2021-01-01") -> BaseGrid:
    """A year of the room under its thermostat with exploratory excitation, 20-minute grid."""
    start_s = parse_utc(start)
    config = SimulationConfig(
        start_s=start_s,
        days=days,
        seed=case.seed,
        disturbances=Disturbances.from_names(["blinds"] if case.blinds else []),
    )
    climate = CLIMATES[case.climate]
    end_s = start_s + days * 86400
    if isinstance(climate, str):
        series = read_weather(WEATHER_DIR / climate)
        weather = resample(weather_for_period(series, start_s, end_s), STEP_S).window(
            start_s, end_s
        )
    else:
        weather = synthetic_weather(start_s, days, case.seed, climate=climate)
    sim = simulate(weather, config, case.params)
    table = MeasurementTable(
        time_s=sim.time_s.astype(np.float64),
        room_temperature_c=sim.room_temperature_c,
        neighbor_temperature_c=sim.neighbor_temperature_c,
        ambient_temperature_c=sim.ambient_temperature_c,
        solar_irradiance_w_m2=sim.solar_irradiance_w_m2,
        heat_energy_kwh=sim.heat_energy_kwh,
        source=case.name,
    )
    return to_base_grid(table).grid
