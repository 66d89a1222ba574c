"""Weather forecasts: the forecast type, perfect forecasts with a seeded error, persistence.

A :class:`WeatherForecast` follows the measurement table's convention, not the weather grid's
(:mod:`models.weather.series`): ``time_s[k]`` is the **end** of forecast interval ``k``;
``ambient_temperature_c[k]`` is the temperature at that instant (linear between the weather's
interval midpoints) and ``solar_irradiance_w_m2[k]`` the mean over the interval, so a forecast row
and a measurement row with the same timestamp mean the same thing. The first interval starts at the
forecast origin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.errors import ConfigError, DataError
from models.timebase import BASE_PERIOD_S, format_utc
from models.weather.series import WeatherSeries, resample, temperature_at

_DAY_S = 86400


@dataclass(frozen=True, eq=False)
class WeatherForecast:
    """A weather forecast on the measurement table's convention.

    time_s : int64, shape (n,), end of every forecast interval, UTC epoch seconds
    (``origin_s + step_s * (1..n)``); ambient_temperature_c : shape (n,), C, at ``time_s``;
    solar_irradiance_w_m2 : shape (n,), W/m2, interval means, >= 0; step_s : s.
    """

    time_s: NDArray[np.int64]
    ambient_temperature_c: NDArray[np.float64]
    solar_irradiance_w_m2: NDArray[np.float64]
    step_s: int

    def __post_init__(self) -> None:
        series = WeatherSeries(
            self.time_s, self.ambient_temperature_c, self.solar_irradiance_w_m2, self.step_s
        )
        object.__setattr__(self, "time_s", series.time_s)
        object.__setattr__(self, "ambient_temperature_c", series.ambient_temperature_c)
        object.__setattr__(self, "solar_irradiance_w_m2", series.solar_irradiance_w_m2)

    @property
    def origin_s(self) -> int:
        """Start of the first forecast interval (the time the forecast was made for)."""
        return int(self.time_s[0]) - self.step_s


@dataclass(frozen=True)
class ForecastError:
    """Error added to a perfect forecast; all zero (the default) gives the true future.

    Temperature: an AR(1) error e_k = ar * e_{k-1} + w_k, w_k ~ N(0, sigma^2), e_0 ~ N(0, sigma^2),
    with sigma such that e_k grows towards ``temperature_std_k`` at long lead times.
    Irradiance: multiplicative, I_k * max(0, 1 + r_k), r_k an AR(1) of stationary standard
    deviation ``irradiance_rel_std``.
    """

    temperature_std_k: float = 0.0
    temperature_ar: float = 0.95
    irradiance_rel_std: float = 0.0
    irradiance_ar: float = 0.8

    def __post_init__(self) -> None:
        for key in ("temperature_std_k", "irradiance_rel_std"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"forecast error: {key} must be finite and >= 0, got {value!r}")
        for key in ("temperature_ar", "irradiance_ar"):
            value = getattr(self, key)
            if not (0.0 <= value < 1.0):
                raise ConfigError(f"forecast error: {key} must be in [0, 1), got {value!r}")


def perfect_forecast(
    weather: WeatherSeries,
    t0_s: int,
    horizon_s: int,
    step_s: int = BASE_PERIOD_S,
    *,
    error: ForecastError | None = None,
    seed: int | np.random.Generator | None = None,
) -> WeatherForecast:
    """The true weather over (t0_s, t0_s + horizon_s], plus optional error.

    ``ceil(horizon_s / step_s)`` intervals of ``step_s`` s after the origin ``t0_s`` (UTC epoch
    seconds); ``weather`` must cover [t0_s, t0_s + ceil(horizon_s / step_s) * step_s). Without
    ``error`` the forecast is the true future. An int ``seed`` draws the error from
    ``default_rng([seed, t0_s // 60])``: reproducible and different for every origin.
    """
    n = _horizon_steps(horizon_s, step_s)
    ghi = _irradiance_means(weather, t0_s, n, step_s)
    times = t0_s + step_s * np.arange(1, n + 1, dtype=np.int64)
    temp = temperature_at(weather, times)
    err = error or ForecastError()
    if err.temperature_std_k > 0.0 or err.irradiance_rel_std > 0.0:
        if isinstance(seed, np.random.Generator):
            rng = seed
        elif seed is None:
            rng = np.random.default_rng()
        else:
            rng = np.random.default_rng([int(seed), t0_s // 60 + (1 << 40)])
        temp = temp + _ar1(rng, n, err.temperature_std_k, err.temperature_ar, stationary=False)
        rel = _ar1(rng, n, err.irradiance_rel_std, err.irradiance_ar, stationary=True)
        ghi = ghi * np.maximum(0.0, 1.0 + rel)
    return WeatherForecast(times, temp, ghi, step_s)


def persistence_forecast(
    history: WeatherSeries, t0_s: int, horizon_s: int, step_s: int = BASE_PERIOD_S
) -> WeatherForecast:
    """A forecast from the past only: temperature held, irradiance as 24 hours earlier.

    Temperature: the latest value, that of the weather interval ending at ``t0_s``, held.
    Irradiance: the mean over the same interval one day earlier (two days earlier for leads beyond
    24 h), which keeps the daily cycle that a held value would lose.
    ``history`` must cover [t0_s - 24 h - step_s, t0_s) or the DataError says what is missing.
    """
    n = _horizon_steps(horizon_s, step_s)
    if not history.start_s < t0_s <= history.end_s:
        raise DataError(f"forecast needs weather up to {format_utc(t0_s)}; the series covers "
                        f"{format_utc(history.start_s)}..{format_utc(history.end_s)}")
    last_temp = history.ambient_temperature_c[(t0_s - 1 - history.start_s) // history.step_s]
    lags = _DAY_S * (1 + (np.arange(n) * step_s) // _DAY_S)
    ghi = np.empty(n)
    for k in range(n):
        start = t0_s + k * step_s - int(lags[k])
        ghi[k] = _irradiance_means(history, start, 1, step_s)[0]
    times = t0_s + step_s * np.arange(1, n + 1, dtype=np.int64)
    return WeatherForecast(times, np.full(n, float(last_temp)), ghi, step_s)


def _horizon_steps(horizon_s: int, step_s: int) -> int:
    if step_s <= 0 or horizon_s <= 0:
        raise ConfigError(f"forecast: horizon_s and step_s must be positive, got {horizon_s}, "
                          f"{step_s}")
    return -(-int(horizon_s) // int(step_s))


def _irradiance_means(
    weather: WeatherSeries, start_s: int, n: int, step_s: int
) -> NDArray[np.float64]:
    """Irradiance means over [start_s + k step_s, start_s + (k+1) step_s), k < n."""
    end_s = start_s + n * step_s
    if start_s < weather.start_s or end_s > weather.end_s:
        raise DataError(f"forecast needs weather over {format_utc(start_s)}..{format_utc(end_s)}; "
                        f"the series covers {format_utc(weather.start_s)}.."
                        f"{format_utc(weather.end_s)}")
    fine = math.gcd(weather.step_s, step_s, start_s - weather.start_s)
    lo = start_s - (start_s - weather.start_s) % weather.step_s
    hi = end_s + (-(end_s - weather.start_s)) % weather.step_s
    part = resample(weather.window(lo, hi), fine)
    i0 = (start_s - part.start_s) // fine
    m = step_s // fine
    ghi: NDArray[np.float64] = part.solar_irradiance_w_m2[i0 : i0 + n * m].reshape(n, m).mean(1)
    return ghi


def _ar1(
    rng: np.random.Generator, n: int, std: float, ar: float, *, stationary: bool
) -> NDArray[np.float64]:
    """AR(1) path of length n; stationary std ``std``, or growing from one innovation if not."""
    if std == 0.0:
        return np.zeros(n)
    sigma = std * math.sqrt(1.0 - ar * ar)
    w = rng.normal(0.0, sigma, size=n)
    w[0] = rng.normal(0.0, std if stationary else sigma)
    out = np.empty(n)
    acc = 0.0
    for k in range(n):
        acc = ar * acc + w[k]
        out[k] = acc
    return out


__all__: Sequence[str] = (
    "ForecastError",
    "WeatherForecast",
    "perfect_forecast",
    "persistence_forecast",
)
