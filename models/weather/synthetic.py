"""Synthetic weather: solar geometry, clear-sky irradiance and a stochastic climate.

The series follow the conventions of :mod:`models.weather.series`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from models.errors import ConfigError
from models.weather.series import WeatherSeries

#: Dübendorf (Empa NEST, UMAR)
DUEBENDORF_LATITUDE_DEG = 47.40
DUEBENDORF_LONGITUDE_DEG = 8.61

_DAY_S = 86400


@dataclass(frozen=True)
class SyntheticClimate:
    """Parameters of :func:`synthetic_weather`; defaults resemble Dübendorf (Swiss plateau)."""

    latitude_deg: float = DUEBENDORF_LATITUDE_DEG
    longitude_deg: float = DUEBENDORF_LONGITUDE_DEG
    mean_temperature_c: float = 9.5
    seasonal_amplitude_k: float = 9.5
    warmest_day_of_year: float = 201.0
    daily_amplitude_k: float = 5.5
    synoptic_std_k: float = 3.0
    mean_cloudiness: float = 0.6
    cloud_beta_sum: float = 1.6
    hourly_cloud_std: float = 0.25
    cloud_exponent: float = 2.0
    periods_days: tuple[float, ...] = field(default=(3.1, 4.7, 6.3, 9.1, 13.7, 21.0))

    def __post_init__(self) -> None:
        if not (-90.0 <= self.latitude_deg <= 90.0):
            raise ConfigError(f"synthetic weather: latitude_deg out of range: {self.latitude_deg}")
        if not (-180.0 <= self.longitude_deg <= 180.0):
            raise ConfigError(
                f"synthetic weather: longitude_deg out of range: {self.longitude_deg}"
            )
        if not (0.0 < self.mean_cloudiness < 1.0):
            raise ConfigError(
                f"synthetic weather: mean_cloudiness must be in (0, 1), got {self.mean_cloudiness}"
            )


def solar_cos_zenith(
    time_s: NDArray[np.float64] | NDArray[np.int64],
    latitude_deg: float = DUEBENDORF_LATITUDE_DEG,
    longitude_deg: float = DUEBENDORF_LONGITUDE_DEG,
) -> NDArray[np.float64]:
    """Cosine of the solar zenith angle at UTC epoch seconds ``time_s`` (any shape).

    NOAA's low-precision formulas (Spencer's series for declination and equation of time);
    accurate to a few tenths of a degree, plenty for building gains.
    """
    t = np.asarray(time_s, dtype=np.float64)
    days = t / _DAY_S
    year_start = (
        np.floor(days).astype("datetime64[D]").astype("datetime64[Y]").astype("datetime64[D]")
    ).astype(np.float64)
    gamma = 2.0 * np.pi / 365.0 * (days - year_start)
    eqtime_min = 229.18 * (0.000075 + 0.001868 * np.cos(gamma) - 0.032077 * np.sin(gamma)
                           - 0.014615 * np.cos(2 * gamma) - 0.040849 * np.sin(2 * gamma))
    decl = (0.006918 - 0.399912 * np.cos(gamma) + 0.070257 * np.sin(gamma)
            - 0.006758 * np.cos(2 * gamma) + 0.000907 * np.sin(2 * gamma)
            - 0.002697 * np.cos(3 * gamma) + 0.00148 * np.sin(3 * gamma))
    true_solar_min = np.mod(t, _DAY_S) / 60.0 + eqtime_min + 4.0 * longitude_deg
    hour_angle = np.deg2rad(true_solar_min / 4.0 - 180.0)
    lat = np.deg2rad(latitude_deg)
    cosz: NDArray[np.float64] = (
        np.sin(lat) * np.sin(decl) + np.cos(lat) * np.cos(decl) * np.cos(hour_angle)
    )
    return cosz


def clear_sky_ghi(
    time_s: NDArray[np.float64] | NDArray[np.int64],
    latitude_deg: float = DUEBENDORF_LATITUDE_DEG,
    longitude_deg: float = DUEBENDORF_LONGITUDE_DEG,
) -> NDArray[np.float64]:
    """Clear-sky global horizontal irradiance in W/m2 (Haurwitz model) at ``time_s``, any shape."""
    cosz = solar_cos_zenith(time_s, latitude_deg, longitude_deg)
    safe = np.maximum(cosz, 1e-6)
    return np.where(cosz > 0.0, 1098.0 * safe * np.exp(-0.057 / safe), 0.0)


def synthetic_weather(
    start_s: int,
    days: float,
    seed: int,
    *,
    step_s: int = 60,
    climate: SyntheticClimate | None = None,
) -> WeatherSeries:
    """Synthetic weather for [start_s, start_s + days): seasons, days, weather systems, clouds.

    Temperature: annual cosine (warmest on ``warmest_day_of_year``) + daily cosine (warmest at
    15:00 solar time, damped by clouds) + a synoptic anomaly (sinusoids of 3 to 21 days) + a warm
    anomaly on clear days. Irradiance: clear sky (Haurwitz) x cloud transmission 1 - 0.75 c^k
    (Kasten-Czeplak; k = ``cloud_exponent``, set for the Swiss plateau's annual sum), with a daily
    cloud cover c from a beta distribution varied hour by hour.
    Every random quantity is a function of ``seed`` and its calendar day or hour, so windows of
    one seed agree where they overlap. Returns ``ceil(days * 86400 / step_s)`` intervals of
    ``step_s`` seconds from ``start_s``.
    """
    c = climate or SyntheticClimate()
    if not (days > 0 and math.isfinite(days)):
        raise ConfigError(f"synthetic weather: days must be positive, got {days!r}")
    if step_s <= 0 or (_DAY_S % step_s and step_s % _DAY_S):
        raise ConfigError(f"synthetic weather: step_s must divide a day, got {step_s}")
    if seed < 0:
        raise ConfigError(f"synthetic weather: seed must be >= 0, got {seed}")
    n = math.ceil(days * _DAY_S / step_s)
    t = start_s + step_s * np.arange(n, dtype=np.int64)
    # Evaluate at 1-minute resolution (or the step if coarser), then average to the step.
    sub = max(1, step_s // 60)
    sub_step = step_s / sub
    tt = (t[:, None] + sub_step * (np.arange(sub)[None, :] + 0.5)).ravel()
    day_index = np.floor(tt / _DAY_S).astype(np.int64)
    d0, d1 = int(day_index.min()) - 1, int(day_index.max()) + 2
    cloud_day, cloud_hour = _cloud_draws(seed, d0, d1, c)
    # daily cloud cover, interpolated between day centres; hourly variation between hour marks
    day_centres = (np.arange(d0, d1) + 0.5) * _DAY_S
    cover_day = np.interp(tt, day_centres, cloud_day)
    hour_marks = d0 * _DAY_S + 3600.0 * np.arange(cloud_hour.size)
    cover = np.clip(cover_day + np.interp(tt, hour_marks, cloud_hour), 0.0, 1.0)
    transmission = 1.0 - 0.75 * cover**c.cloud_exponent
    ghi = clear_sky_ghi(tt, c.latitude_deg, c.longitude_deg) * transmission
    # temperature
    rng = np.random.default_rng([seed, 1])
    phases = rng.uniform(0.0, 2.0 * np.pi, size=len(c.periods_days))
    amps = rng.uniform(0.5, 1.0, size=len(c.periods_days))
    amps *= c.synoptic_std_k * math.sqrt(2.0) / math.sqrt(float(np.sum(amps**2)))
    tday = tt / _DAY_S
    synoptic = np.zeros_like(tt)
    for period, phase, amp in zip(c.periods_days, phases, amps, strict=True):
        synoptic += amp * np.sin(2.0 * np.pi * tday / period + phase)
    doy = np.mod(tday, 365.2422)  # 0 on 1 January
    seasonal = c.mean_temperature_c + c.seasonal_amplitude_k * np.cos(
        2.0 * np.pi * (doy - c.warmest_day_of_year) / 365.2422
    )
    summer = 0.5 * (1.0 + np.cos(2.0 * np.pi * (doy - 172.0) / 365.2422))
    solar_h = np.mod(tday * 24.0 + c.longitude_deg / 15.0, 24.0)
    daily = c.daily_amplitude_k * (0.6 + 0.4 * summer) * (1.0 - 0.6 * cover_day) * np.cos(
        2.0 * np.pi * (solar_h - 15.0) / 24.0
    )
    clear_bonus = 3.0 * (c.mean_cloudiness - cover_day) * summer
    temp = seasonal + daily + synoptic + clear_bonus
    return WeatherSeries(t, temp.reshape(n, sub).mean(axis=1), ghi.reshape(n, sub).mean(axis=1),
                         step_s)


def _cloud_draws(
    seed: int, d0: int, d1: int, c: SyntheticClimate
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Daily cloud cover for days d0..d1-1 and hourly deviations, each from (seed, day)."""
    a = c.mean_cloudiness * c.cloud_beta_sum
    b = (1.0 - c.mean_cloudiness) * c.cloud_beta_sum
    daily = np.empty(d1 - d0)
    hourly = np.empty(24 * (d1 - d0))
    offset = 1 << 40  # SeedSequence entropy must be non-negative
    for k, day in enumerate(range(d0, d1)):
        rng = np.random.default_rng([seed, 2, day + offset])
        daily[k] = rng.beta(a, b)
        hourly[24 * k : 24 * (k + 1)] = rng.normal(0.0, c.hourly_cloud_std, size=24)
    return daily, hourly


__all__: Sequence[str] = (
    "DUEBENDORF_LATITUDE_DEG",
    "DUEBENDORF_LONGITUDE_DEG",
    "SyntheticClimate",
    "clear_sky_ghi",
    "solar_cos_zenith",
    "synthetic_weather",
)
