"""A year of synthetic measurement-table data from a two-node RC room (benchmarks only).

Air node (2e5 J/K) and building mass (2.5e6 J/K), coupled to the ambient, a neighbouring room
and each other with the conductances of the simulated room (``RoomParameters``); solar gains
through 0.6 m2 of aperture, internal gains, ceiling panels of 80 W/K against 18 C (cooling,
April to October) or 40 C water (heating) with a random duty cycle held for 20 to 120 minutes.
Stepped at 1 minute (exact for the explicit step at these time constants), logged every
``interval_min`` minutes.
"""

from __future__ import annotations

import csv
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

YEAR_START = datetime(2025, 1, 1, tzinfo=UTC)


def synthetic_year(
    days: int = 365, interval_min: int = 5, seed: int = 0, noise_k: float = 0.02
) -> dict[str, np.ndarray]:
    """Columns of the measurement table (``time_s`` = end of each row's interval)."""
    rng = np.random.default_rng(seed)
    n = days * 1440
    t = YEAR_START.timestamp() + 60.0 * np.arange(1, n + 1)
    day = (t - t[0]) / 86400.0
    hour = np.mod(t, 86400.0) / 3600.0
    season = -np.cos(2 * np.pi * (day - 15) / 365.0)  # -1 mid January .. +1 mid July
    weather = np.repeat(rng.normal(0, 1, days + 1), 1440)[:n]
    weather = np.convolve(weather, np.ones(2880) / 2880, mode="same") * 4.0
    ambient = 10 + 10 * season + 5 * np.cos(2 * np.pi * (hour - 15) / 24) + weather
    elevation = np.clip(np.sin(np.pi * (hour - 6 - season) / (12 + 2 * season)), 0, None)
    cloud = np.clip(np.repeat(rng.uniform(0.2, 1.0, days + 1), 1440)[:n], 0, 1)
    ghi = (500 + 350 * season) * elevation**1.3 * cloud
    cooling = (day % 365 > 90) & (day % 365 < 300)
    duty = np.zeros(n)
    k = 0
    while k < n:
        hold = int(rng.integers(20, 121))
        duty[k : k + hold] = rng.choice([0.0, 0.0, rng.uniform(0, 1)])
        k += hold
    t_air, t_mass = 22.0, 22.0
    air = np.empty(n)
    neighbor = 22.5 + 1.5 * season + 0.5 * np.sin(2 * np.pi * day / 3.1)
    panel_w = np.empty(n)
    for i in range(n):
        water = 18.0 if cooling[i] else 40.0
        p = duty[i] * 80.0 * (water - t_air)
        q_air = (
            13 * (ambient[i] - t_air)
            + 138 * (t_mass - t_air)
            + 30 * (neighbor[i] - t_air)
            + 0.3 * ghi[i]
            + 80
            + 0.4 * p
        )
        q_mass = 138 * (t_air - t_mass) + (ambient[i] - t_mass) + 0.3 * ghi[i] + 0.6 * p
        t_air += 60.0 * q_air / 2.0e5
        t_mass += 60.0 * q_mass / 2.5e6
        air[i] = t_air
        panel_w[i] = p
    m = interval_min
    rows = n // m
    sl = slice(m - 1, rows * m, m)
    return {
        "time_s": t[sl],
        "room_temperature": air[sl] + rng.normal(0, noise_k, rows),
        "neighbor_temperature": neighbor[sl] + rng.normal(0, noise_k, rows),
        "ambient_temperature": ambient[sl],
        "solar_irradiance": ghi[: rows * m].reshape(rows, m).mean(axis=1),
        "heat_energy": panel_w[: rows * m].reshape(rows, m).sum(axis=1) * 60.0 / 3.6e6,
    }


def write_csv(columns: dict[str, np.ndarray], path: str | Path) -> Path:
    """Write the columns as a measurement table CSV."""
    out = Path(path)
    names = [k for k in columns if k != "time_s"]
    with out.open("w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["timestamp", *names])
        for i, ts in enumerate(columns["time_s"]):
            stamp = datetime.fromtimestamp(float(ts), tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
            w.writerow([stamp, *(f"{columns[k][i]:.6g}" for k in names)])
    return out
