"""Multi-step rollouts of one or several ICNNs over a horizon, numeric and as affine expressions.

A horizon is a list of steps, each predicted by one network (by default three 20-minute steps,
then two 180-minute ones). From the room temperature history on the base grid, the disturbance
forecast and the heat of each step, a rollout predicts the room temperature at the end of every
step. The features of step s are affine in the earlier predictions and the step energies;
``feature_expressions`` returns those maps, the numeric rollout evaluates them, and the exact
solver builds its constraints from them, all through ``models.icnn.stepping``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.icnn import features as ft
from models.icnn import stepping
from models.icnn.features import BaseGrid
from models.icnn.model import StepModel
from models.timebase import BASE_PERIOD_S

Array = NDArray[np.float64]


@dataclass(frozen=True)
class HorizonStep:
    """One prediction step: starts ``start_period`` base periods after t0, lasts ``periods``."""

    start_period: int
    periods: int
    model: StepModel

    @property
    def end_period(self) -> int:
        return self.start_period + self.periods


@dataclass(frozen=True)
class Horizon:
    """The prediction steps of a rollout, in order, and the history and forecast they need."""

    steps: tuple[HorizonStep, ...]

    @classmethod
    def from_segments(cls, segments: Sequence[tuple[StepModel, int]]) -> Horizon:
        """Horizon from (model, number of steps) pairs, e.g. ``[(m20, 3), (m180, 2)]``."""
        steps: list[HorizonStep] = []
        start = 0
        for model, count in segments:
            if count < 0:
                raise ValueError(f"number of steps must be >= 0, got {count}")
            m = ft.periods_of(model.step_minutes)
            for _ in range(count):
                steps.append(HorizonStep(start, m, model))
                start += m
        if not steps:
            raise ValueError("a horizon needs at least one step")
        return cls(tuple(steps))

    def __post_init__(self) -> None:
        stepping.check_order(self.specs)
        names = {s.model.schema.names for s in self.steps}
        if len(names) > 1:
            raise ValueError(
                "the models of one horizon must share one feature set; got "
                + " and ".join(sorted({s.model.schema.name for s in self.steps}))
            )

    @property
    def specs(self) -> tuple[stepping.StepSpec, ...]:
        """The steps as ``stepping`` walks them."""
        return tuple(
            stepping.StepSpec(s.start_period, s.periods, s.model.schema) for s in self.steps
        )

    @property
    def n_steps(self) -> int:
        return len(self.steps)

    @property
    def history_periods(self) -> int:
        """Base periods of room temperature and irradiance history needed before t0."""
        return stepping.history_periods(self.specs)

    @property
    def forecast_periods(self) -> int:
        """Base periods from t0 to the end of the horizon."""
        return self.steps[-1].end_period

    @property
    def end_offsets_s(self) -> NDArray[np.int64]:
        """Seconds from t0 to the end of each step, shape (S,)."""
        return np.array([s.end_period * BASE_PERIOD_S for s in self.steps], dtype=np.int64)

    @property
    def step_periods(self) -> NDArray[np.int64]:
        """Base periods in each step, shape (S,)."""
        return np.array([s.periods for s in self.steps], dtype=np.int64)


@dataclass(frozen=True)
class RolloutWindow:
    """Initial conditions and disturbances of a batch of B rollouts, on the base grid.

    With H = horizon.history_periods and F = horizon.forecast_periods, index ``H + j`` is grid
    instant ``t0 + j * 20 min`` (or the interval that follows it).

    start_s : shape (B,), UTC epoch seconds of t0
    room_history_c : shape (B, H + 1), room temperature at t0 - H .. t0, C
    neighbor_c : shape (B,), neighbouring room temperature at t0, C
    ambient_c : shape (B, H + F + 1), ambient temperature at t0 - H .. t0 + F (measured, then
        forecast), C
    solar_w_m2 : shape (B, H + F), mean irradiance over the intervals after t0 - H .. t0 + F - 1,
        W/m2
    """

    start_s: NDArray[np.int64]
    room_history_c: Array
    neighbor_c: Array
    ambient_c: Array
    solar_w_m2: Array

    @property
    def batch(self) -> int:
        return int(self.start_s.shape[0])

    def check(self, horizon: Horizon) -> None:
        """Raise ValueError naming the array whose shape does not fit ``horizon``."""
        b, h, f = self.batch, horizon.history_periods, horizon.forecast_periods
        expected = {
            "room_history_c": (b, h + 1),
            "neighbor_c": (b,),
            "ambient_c": (b, h + f + 1),
            "solar_w_m2": (b, h + f),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"rollout window {name}: expected shape {shape}, got {got}")

    @classmethod
    def from_grid(
        cls, grid: BaseGrid, horizon: Horizon, start_index: NDArray[np.int64]
    ) -> RolloutWindow:
        """Windows of measured data starting at grid indices ``start_index`` (shape (B,))."""
        h, f = horizon.history_periods, horizon.forecast_periods
        idx = np.asarray(start_index, dtype=np.int64)
        if idx.size and (idx.min() < h or idx.max() + f >= len(grid)):
            raise ValueError(f"start indices must lie in [{h}, {len(grid) - f - 1}]")
        hist = idx[:, None] + np.arange(-h, 1)[None, :]
        amb = idx[:, None] + np.arange(-h, f + 1)[None, :]
        sol = idx[:, None] + np.arange(-h, f)[None, :]
        return cls(
            start_s=grid.time_s[idx],
            room_history_c=grid.room_temperature_c[hist],
            neighbor_c=grid.neighbor_temperature_c[idx],
            ambient_c=grid.ambient_temperature_c[amb],
            solar_w_m2=grid.solar_irradiance_w_m2[sol],
        )


#: Largest array ``feature_expressions`` builds, bytes; beyond it the caller gets a clear error.
MAX_EXPRESSION_BYTES = 1 << 30


def feature_expressions(horizon: Horizon, window: RolloutWindow) -> Array:
    """Features of every step as affine expressions; shape (B, S, F, 1 + 2 S).

    Basis columns: 0 the constant, ``1 + r`` the predicted change dT_r of step r (K),
    ``1 + S + r`` the heat q_r of step r (kWh); step s depends on dT_r only for r < s. The
    convex features have non-negative coefficients on the dT_r (paper schema) or the
    temperatures (levels schemas). The array grows as B * S^2 (for the MPC's short horizons;
    ``rollout`` is linear in S); ValueError beyond MAX_EXPRESSION_BYTES.
    """
    window.check(horizon)
    n_steps = horizon.n_steps
    k = 1 + 2 * n_steps
    b = window.batch
    specs = horizon.specs
    n_features = specs[0].schema.n_features
    history_periods = window.room_history_c.shape[1] + n_steps
    size = b * (n_steps * n_features + history_periods) * k * 8
    if size > MAX_EXPRESSION_BYTES:
        raise ValueError(
            f"feature expressions of {b} rollouts over {n_steps} steps need {size / 2**30:.1f} "
            f"GiB (B * S^2 growth), above {MAX_EXPRESSION_BYTES / 2**30:.0f} GiB; use rollout() "
            "for numeric predictions, or fewer steps or rollouts"
        )
    history = np.zeros((b, window.room_history_c.shape[1], k))
    history[..., 0] = window.room_history_c
    heat = np.zeros((b, n_steps, k))
    heat[:, np.arange(n_steps), 1 + n_steps + np.arange(n_steps)] = 1.0
    out = np.zeros((b, n_steps, n_features, k))

    def advance(s: int, features: Array) -> Array:
        out[:, s] = features
        change = np.zeros((b, k))
        change[:, 1 + s] = 1.0
        return change

    stepping.run_steps(specs, _known(horizon, window), history, heat, advance)
    return out


def _known(horizon: Horizon, window: RolloutWindow) -> Array:
    """The known columns of every step, (B, S, 7) (``stepping.known_columns``)."""
    return stepping.known_columns(
        horizon.specs, window.start_s, window.ambient_c, window.solar_w_m2, window.neighbor_c
    )


@dataclass(frozen=True)
class RolloutResult:
    """Predicted trajectory of B rollouts over S steps.

    room_temperature_c : shape (B, S), C, at the end of each step
    delta_k : shape (B, S), predicted change over each step, K
    end_time_s : shape (B, S), UTC epoch seconds of the end of each step
    """

    room_temperature_c: Array
    delta_k: Array
    end_time_s: NDArray[np.int64]


def rollout(horizon: Horizon, window: RolloutWindow, heat_energy_kwh: Array) -> RolloutResult:
    """Predict the room temperature at the end of every step.

    Parameters
    ----------
    heat_energy_kwh : shape (B, S), heat delivered by the panels in each step, kWh (< 0 cooling)
    """
    q = np.asarray(heat_energy_kwh, dtype=np.float64)
    if q.shape != (window.batch, horizon.n_steps):
        raise ValueError(
            f"heat_energy_kwh: expected shape {(window.batch, horizon.n_steps)}, got {q.shape}"
        )
    # Numerically, step by step: memory O(B (H + S)), not the O(B S^2) of feature_expressions.
    window.check(horizon)
    n_steps = horizon.n_steps
    delta = np.zeros((window.batch, n_steps))

    def advance(s: int, features: Array) -> Array:
        delta[:, s] = horizon.steps[s].model.predict(features[..., 0])
        change: Array = delta[:, s, None]
        return change

    stepping.run_steps(
        horizon.specs,
        _known(horizon, window),
        window.room_history_c[..., None],
        q[..., None],
        advance,
    )
    temperature = window.room_history_c[:, -1:] + np.cumsum(delta, axis=1)
    return RolloutResult(
        room_temperature_c=temperature,
        delta_k=delta,
        end_time_s=window.start_s[:, None] + horizon.end_offsets_s[None, :],
    )


def measured_step_values(
    grid: BaseGrid, horizon: Horizon, start_index: NDArray[np.int64]
) -> tuple[Array, Array]:
    """Measured heat per step (B, S) in kWh and room temperature at step ends (B, S) in C."""
    idx = np.asarray(start_index, dtype=np.int64)
    heat = np.stack(
        [
            ft.interval_means(grid.heat_energy_kwh, idx + s.start_period, s.periods) * s.periods
            for s in horizon.steps
        ],
        axis=1,
    )
    temp = np.stack([grid.room_temperature_c[idx + s.end_period] for s in horizon.steps], axis=1)
    return heat, temp


def valid_starts(grid: BaseGrid, horizon: Horizon, stride: int = 1) -> NDArray[np.int64]:
    """Grid indices from which a rollout over ``horizon`` has every value it needs."""
    h, f = horizon.history_periods, horizon.forecast_periods
    candidates = np.arange(h, len(grid) - f, max(int(stride), 1), dtype=np.int64)
    if candidates.size == 0:
        return candidates
    window = RolloutWindow.from_grid(grid, horizon, candidates)
    heat, temp = measured_step_values(grid, horizon, candidates)
    ok = (
        np.all(np.isfinite(window.room_history_c), axis=1)
        & np.isfinite(window.neighbor_c)
        & np.all(np.isfinite(window.ambient_c), axis=1)
        & np.all(np.isfinite(window.solar_w_m2), axis=1)
        & np.all(np.isfinite(heat), axis=1)
        & np.all(np.isfinite(temp), axis=1)
    )
    valid: NDArray[np.int64] = candidates[ok]
    return valid


def multi_step_mse(
    grid: BaseGrid, horizon: Horizon, start_index: NDArray[np.int64] | None = None
) -> tuple[float, int]:
    """MSE in K^2 of the predicted room temperature at the end of the horizon, and the count.

    The rollout is driven by the measured heat and weather (a perfect forecast), from every
    valid start index (or the given ones).
    """
    idx = valid_starts(grid, horizon) if start_index is None else np.asarray(start_index)
    if idx.size == 0:
        return float("nan"), 0
    window = RolloutWindow.from_grid(grid, horizon, idx)
    heat, temp = measured_step_values(grid, horizon, idx)
    result = rollout(horizon, window, heat)
    err = result.room_temperature_c[:, -1] - temp[:, -1]
    return float(np.mean(err**2)), int(idx.size)
