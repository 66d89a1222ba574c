"""The paper's feature set (eq. 9) on a 20-minute base grid, for training and for rollouts.

Point signals (temperatures) are values at the grid instants ``t_j``; interval signals
(irradiance, heat) belong to the interval ``(t_j, t_{j+1}]`` that *follows* ``t_j``. A model of
sampling time ``m`` base periods (1 for 20 min, 9 for 180 min) predicts
``dT = T(t_{j+m}) - T(t_j)`` from

==  =======================  ===================================================  ========
 #  name                     definition at step start t_j                         convex
==  =======================  ===================================================  ========
 0  solar_k                  mean irradiance over (t_j, t_{j+m}], W/m2             no
 1  solar_k1                 mean irradiance over (t_{j-m}, t_j], W/m2             no
 2  solar_k2                 mean irradiance over (t_{j-2m}, t_{j-m}], W/m2        no
 3  time_sin                 sin(2 pi * UTC time of day / 24 h)                    no
 4  time_cos                 cos(2 pi * UTC time of day / 24 h)                    no
 5  room_minus_neighbor      T(t_j) - T_neighbor(t_j), K                           no
 6  room_minus_ambient       T(t_j) - T_ambient(t_j), K                            yes
 7  delta_k                  T(t_j) - T(t_{j-m}), K                                yes
 8  delta_k1                 T(t_{j-m}) - T(t_{j-2m}), K                           yes
 9  delta_k2                 T(t_{j-2m}) - T(t_{j-3m}), K                          yes
10  heat_energy              heat delivered over (t_j, t_{j+m}], kWh (< 0 cooling)  yes
==  =======================  ===================================================  ========

"convex" marks the PICNN's convex inputs y. Along a rollout every convex feature is a constant
plus a non-negative combination of earlier predictions (``feature_expressions``), and
``room_minus_neighbor`` is held at the start of the horizon (paper footnote 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.timebase import BASE_PERIOD_S

Array = NDArray[np.float64]

SECONDS_PER_DAY = 86400.0

FEATURE_NAMES: tuple[str, ...] = (
    "solar_k",
    "solar_k1",
    "solar_k2",
    "time_sin",
    "time_cos",
    "room_minus_neighbor",
    "room_minus_ambient",
    "delta_k",
    "delta_k1",
    "delta_k2",
    "heat_energy",
)
CONVEX_FEATURES: tuple[str, ...] = (
    "room_minus_ambient",
    "delta_k",
    "delta_k1",
    "delta_k2",
    "heat_energy",
)
CONVEX_INDEX: tuple[int, ...] = tuple(FEATURE_NAMES.index(n) for n in CONVEX_FEATURES)
CONTEXT_INDEX: tuple[int, ...] = tuple(
    i for i in range(len(FEATURE_NAMES)) if i not in CONVEX_INDEX
)
N_FEATURES = len(FEATURE_NAMES)
HEAT_ENERGY_INDEX = FEATURE_NAMES.index("heat_energy")
#: Features a model reads from the past, in its own periods (delta_k2 reaches back 3 periods).
HISTORY_PERIODS_PER_STEP = 3


def periods_of(step_minutes: int) -> int:
    """Number of base periods in a model step of ``step_minutes``; must divide evenly."""
    seconds = int(step_minutes) * 60
    if seconds <= 0 or seconds % BASE_PERIOD_S:
        raise ValueError(
            f"step_minutes must be a positive multiple of {BASE_PERIOD_S // 60}, got {step_minutes}"
        )
    return seconds // BASE_PERIOD_S


@dataclass(frozen=True)
class BaseGrid:
    """Measurements on the 20-minute base grid; NaN where a value is missing.

    Attributes
    ----------
    start_s : UTC epoch seconds of t_0, a multiple of BASE_PERIOD_S
    room_temperature_c, neighbor_temperature_c, ambient_temperature_c : shape (n,), C, at t_j
    solar_irradiance_w_m2 : shape (n,), W/m2, mean over (t_j, t_{j+1}]
    heat_energy_kwh : shape (n,), kWh delivered over (t_j, t_{j+1}], negative when cooling
    """

    start_s: int
    room_temperature_c: Array
    neighbor_temperature_c: Array
    ambient_temperature_c: Array
    solar_irradiance_w_m2: Array
    heat_energy_kwh: Array

    def __post_init__(self) -> None:
        if self.start_s % BASE_PERIOD_S:
            raise ValueError(f"start_s must be a multiple of {BASE_PERIOD_S}, got {self.start_s}")
        n = self.room_temperature_c.shape
        for name in (
            "neighbor_temperature_c",
            "ambient_temperature_c",
            "solar_irradiance_w_m2",
            "heat_energy_kwh",
        ):
            if getattr(self, name).shape != n:
                raise ValueError(f"{name}: expected shape {n}, got {getattr(self, name).shape}")

    def __len__(self) -> int:
        return int(self.room_temperature_c.shape[0])

    @property
    def time_s(self) -> NDArray[np.int64]:
        """UTC epoch seconds of every grid instant, shape (n,)."""
        return self.start_s + BASE_PERIOD_S * np.arange(len(self), dtype=np.int64)


def time_of_day_features(time_s: Array) -> tuple[Array, Array]:
    """(sin, cos) of the UTC time of day for epoch seconds of any shape."""
    phase = 2.0 * np.pi * np.mod(np.asarray(time_s, dtype=np.float64), SECONDS_PER_DAY)
    phase /= SECONDS_PER_DAY
    return np.sin(phase), np.cos(phase)


def feature_expressions(
    *,
    time_s: Array,
    temperature: Array,
    ambient_c: Array,
    solar_w_m2: Array,
    room_minus_neighbor: Array,
    heat_energy: Array,
) -> Array:
    """The 11 features at step starts as affine expressions over a basis of size K.

    Column 0 of the basis is the constant 1, the other K - 1 the caller's unknowns (predicted
    step changes, step energies); K = 1 is a plain evaluation. Shapes: ``time_s`` (...,), UTC
    epoch seconds of t_j; ``temperature`` (..., 4, K), T(t_j), T(t_{j-m}), T(t_{j-2m}),
    T(t_{j-3m}) in C; ``ambient_c`` (...,), C; ``solar_w_m2`` (..., 3), the step's and the two
    earlier mean irradiances, W/m2; ``room_minus_neighbor`` (..., K), K; ``heat_energy``
    (..., K), kWh. Returns shape (..., 11, K) in the order of FEATURE_NAMES.
    """
    k = temperature.shape[-1]
    out = np.zeros((*temperature.shape[:-2], N_FEATURES, k))
    sin, cos = time_of_day_features(time_s)
    out[..., 0:3, 0] = solar_w_m2
    out[..., 3, 0] = sin
    out[..., 4, 0] = cos
    out[..., 5, :] = room_minus_neighbor
    out[..., 6, :] = temperature[..., 0, :]
    out[..., 6, 0] -= ambient_c
    out[..., 7:10, :] = temperature[..., 0:3, :] - temperature[..., 1:4, :]
    out[..., 10, :] = heat_energy
    return out


def interval_means(values: Array, starts: NDArray[np.int64], periods: int) -> Array:
    """Mean of ``values[..., s : s + periods]`` for each start s (NaN if any value is NaN).

    values : shape (..., n) of an interval signal; starts : shape (b,) indices; returns (..., b).
    """
    # NaN must not enter the running sum, or it would poison every later window
    missing = ~np.isfinite(values)
    zero = np.zeros((*values.shape[:-1], 1))
    cumulative = np.concatenate([zero, np.cumsum(np.where(missing, 0.0, values), axis=-1)], -1)
    n_missing = np.concatenate([zero, np.cumsum(missing, axis=-1)], axis=-1)
    means = (cumulative[..., starts + periods] - cumulative[..., starts]) / periods
    return np.where(n_missing[..., starts + periods] > n_missing[..., starts], np.nan, means)


@dataclass(frozen=True)
class TrainingSamples:
    """One-step training pairs of one sampling time.

    features : shape (N, 11) in FEATURE_NAMES order; target_k : shape (N,), dT over the step in K;
    start_index : shape (N,), base-grid index j of each sample's step start;
    n_candidates, n_dropped : grid positions considered, and dropped for a missing value;
    history_periods : base periods of history a sample reads (None: eq. 9's 3 steps).
    """

    features: Array
    target_k: Array
    start_index: NDArray[np.int64]
    step_minutes: int
    n_candidates: int
    n_dropped: int
    history_periods: int | None = None


def training_samples(grid: BaseGrid, step_minutes: int, stride: int = 1) -> TrainingSamples:
    """Feature rows and targets at every ``stride``-th grid index where all values exist.

    A sample at index j needs T at j-3m .. j+m, irradiance over (t_{j-2m}, t_{j+m}] and the heat
    over the step; samples needing a missing (NaN) value are dropped and counted.
    """
    m = periods_of(step_minutes)
    n = len(grid)
    first, last = HISTORY_PERIODS_PER_STEP * m, n - m - 1
    starts = np.arange(first, last + 1, max(int(stride), 1), dtype=np.int64)
    if starts.size == 0:
        empty = np.zeros((0, N_FEATURES))
        return TrainingSamples(empty, np.zeros(0), starts, step_minutes, 0, 0)
    room = grid.room_temperature_c
    temps = np.stack([room[starts - i * m] for i in range(4)], axis=-1)[..., None]
    solar = np.stack(
        [interval_means(grid.solar_irradiance_w_m2, starts - i * m, m) for i in range(3)], axis=-1
    )
    heat = interval_means(grid.heat_energy_kwh, starts, m) * m
    features = feature_expressions(
        time_s=grid.time_s[starts].astype(np.float64),
        temperature=temps,
        ambient_c=grid.ambient_temperature_c[starts],
        solar_w_m2=solar,
        room_minus_neighbor=(room[starts] - grid.neighbor_temperature_c[starts])[:, None],
        heat_energy=heat[:, None],
    )[..., 0]
    target = room[starts + m] - room[starts]
    valid = np.all(np.isfinite(features), axis=1) & np.isfinite(target)
    return TrainingSamples(
        features=features[valid],
        target_k=target[valid],
        start_index=starts[valid],
        step_minutes=step_minutes,
        n_candidates=int(starts.size),
        n_dropped=int((~valid).sum()),
    )
