"""A known linear RC room on the 20-minute grid, for the training and baseline tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.icnn.features import BaseGrid
from models.timebase import BASE_PERIOD_S

START_S = 1735689600  # 2025-01-01T00:00:00Z
DAY = 72  # base periods per day


def disturbances(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    k = np.arange(n)
    day_phase = 2 * np.pi * k / DAY
    hold = np.repeat(rng.uniform(-0.3, 0.0, n // 3 + 1), 3)[:n]
    return {
        "ambient": 12 + 6 * np.sin(day_phase - 2) + np.cumsum(rng.normal(0, 0.05, n)),
        "neighbor": 23 + 0.8 * np.sin(2 * np.pi * k / (3.3 * DAY)),
        "solar": np.clip(600 * np.sin(day_phase - np.pi / 2), 0, None),
        "heat": np.where(rng.uniform(size=n) < 0.3, 0.0, hold),
    }


def rc_grid(days: int = 40, seed: int = 0, noise_k: float = 0.005) -> BaseGrid:
    """A known linear RC room on the 20-minute grid:

    T_{k+1} = T_k + 0.03 (T_amb - T_k) + 0.05 (T_nb - T_k) + 5e-4 solar_k + 2 q_k + w_k
    (q_k in kWh over the interval, w_k ~ N(0, noise_k)).
    """
    rng = np.random.default_rng(seed)
    n = days * DAY
    d = disturbances(rng, n)
    room = np.empty(n)
    room[0] = 23.0
    for k in range(n - 1):
        room[k + 1] = (
            room[k]
            + 0.03 * (d["ambient"][k] - room[k])
            + 0.05 * (d["neighbor"][k] - room[k])
            + 5e-4 * d["solar"][k]
            + 2.0 * d["heat"][k]
            + rng.normal(0, noise_k)
        )
    return BaseGrid(START_S, room, d["neighbor"], d["ambient"], d["solar"], d["heat"])


def measurement_csv(grid: BaseGrid, path: Path) -> Path:
    """The grid as a 20-minute measurement table (row k ends at t_k)."""
    lines = [",".join(("timestamp", *ft_columns()))]
    for k in range(1, len(grid)):
        stamp = str(np.datetime64(int(grid.start_s + k * BASE_PERIOD_S), "s")) + "Z"
        lines.append(
            f"{stamp},{grid.room_temperature_c[k]:.17g},{grid.neighbor_temperature_c[k]:.17g},"
            f"{grid.ambient_temperature_c[k]:.17g},{grid.solar_irradiance_w_m2[k - 1]:.17g},"
            f"{grid.heat_energy_kwh[k - 1]:.17g}"
        )
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def ft_columns() -> tuple[str, ...]:
    return ("room_temperature", "neighbor_temperature", "ambient_temperature",
            "solar_irradiance", "heat_energy")  # fmt: skip
