"""Rollout windows of the measured data, and numeric rollouts over them (numpy only).

A rollout sample is a window of the measured data from which one model rolls out K steps: the
room temperature history its schema needs, the known columns of every step (weather, time, the
neighbour at the start), the measured heat of every step and the measured room temperature at
every step end. Validation and the candidate gate roll models out on them with
:func:`simulate`, through ``stepping.run_steps``, the MPC's own loop and feature code; the
multi-step training of ``models.icnn.multistep`` runs the same loop in torch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.icnn import features as ft
from models.icnn import stepping
from models.icnn.features import BaseGrid
from models.icnn.masks import window_inside
from models.icnn.schema import FeatureSchema
from models.icnn.schema import known_columns as schema_known_columns

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class RolloutSamples:
    """K-step windows of one sampling time and schema.

    start_index : shape (N,), base-grid index of each window's t0
    known : shape (N, K, 7), known columns of every step (``models.icnn.schema``)
    history_c : shape (N, H + 1), room temperature at t0 - H .. t0 (base grid), C
    heat_kwh : shape (N, K), measured heat of every step, kWh
    target_c : shape (N, K), measured room temperature at every step end, C
    n_candidates, n_dropped : windows considered, and dropped for a missing value
    """

    step_minutes: int
    steps: int
    schema: FeatureSchema
    start_index: NDArray[np.int64]
    known: Array
    history_c: Array
    heat_kwh: Array
    target_c: Array
    n_candidates: int
    n_dropped: int

    @property
    def specs(self) -> tuple[stepping.StepSpec, ...]:
        return stepping.uniform_specs(ft.periods_of(self.step_minutes), self.schema, self.steps)

    @property
    def size(self) -> int:
        return int(self.start_index.size)

    @property
    def window(self) -> tuple[int, int]:
        """(before, after): base periods each window reads before and after its t0."""
        return stepping.history_periods(self.specs), self.steps * ft.periods_of(self.step_minutes)

    def first_step(self) -> tuple[Array, Array]:
        """One-step features (N, F) of the first step (all measured) and its change (N,) in K."""
        m = ft.periods_of(self.step_minutes)
        lags = self.schema.lags
        h = self.history_c.shape[1] - 1
        temps = self.history_c[:, h - m * np.arange(lags)][..., None]
        x = self.schema.expressions(
            self.known[:, 0], temps, self.history_c[:, -1:], self.heat_kwh[:, :1]
        )[..., 0]
        return x, self.target_c[:, 0] - self.history_c[:, -1]

    def subset(self, rows: NDArray[np.int64]) -> RolloutSamples:
        r = np.asarray(rows, dtype=np.int64)
        return RolloutSamples(
            self.step_minutes,
            self.steps,
            self.schema,
            self.start_index[r],
            self.known[r],
            self.history_c[r],
            self.heat_kwh[r],
            self.target_c[r],
            int(r.size),
            0,
        )


def rollout_samples(
    grid: BaseGrid,
    step_minutes: int,
    schema: FeatureSchema,
    steps: int,
    starts: NDArray[np.int64] | None = None,
) -> RolloutSamples:
    """Every window (or those at ``starts``) with all the values a K-step rollout needs."""
    if int(steps) < 1:
        raise ValueError(f"rollout steps must be >= 1, got {steps}")
    m = ft.periods_of(step_minutes)
    specs = stepping.uniform_specs(m, schema, int(steps))
    h = stepping.history_periods(specs)
    n = len(grid)
    if starts is None:
        idx = np.arange(h, n - steps * m, dtype=np.int64)
    else:
        idx = np.asarray(starts, dtype=np.int64)
        idx = idx[(idx >= h) & (idx < n - steps * m)]
    history = grid.room_temperature_c[idx[:, None] + np.arange(-h, 1)[None, :]]
    step_start = idx[:, None] + m * np.arange(steps)[None, :]  # (N, K)
    solar = np.stack(
        [
            ft.interval_means(grid.solar_irradiance_w_m2, step_start.ravel() - i * m, m)
            for i in range(3)
        ],
        axis=-1,
    ).reshape(*step_start.shape, 3)
    known = schema_known_columns(
        grid.time_s[step_start].astype(np.float64),
        solar,
        grid.ambient_temperature_c[step_start],
        np.repeat(grid.neighbor_temperature_c[idx][:, None], steps, axis=1),
    )
    heat = (ft.interval_means(grid.heat_energy_kwh, step_start.ravel(), m) * m).reshape(
        step_start.shape
    )
    target = grid.room_temperature_c[step_start + m]
    ok = (
        np.all(np.isfinite(history), axis=1)
        & np.all(np.isfinite(known), axis=(1, 2))
        & np.all(np.isfinite(heat), axis=1)
        & np.all(np.isfinite(target), axis=1)
    )
    return RolloutSamples(
        step_minutes=int(step_minutes),
        steps=int(steps),
        schema=schema,
        start_index=idx[ok],
        known=known[ok],
        history_c=history[ok],
        heat_kwh=heat[ok],
        target_c=target[ok],
        n_candidates=int(idx.size),
        n_dropped=int((~ok).sum()),
    )


def samples_inside(samples: RolloutSamples, mask: BoolArray) -> NDArray[np.int64]:
    """Rows of ``samples`` whose whole window (history .. last step end) lies inside ``mask``."""
    before, after = samples.window
    return np.flatnonzero(window_inside(mask, samples.start_index, before, after))


def evenly_spaced(n: int, at_most: int | None) -> NDArray[np.int64]:
    """Indices of at most ``at_most`` of ``n`` items, evenly spaced, first and last included
    (all of them where ``at_most`` is None or not less than ``n``)."""
    if at_most is None or n <= at_most:
        return np.arange(n, dtype=np.int64)
    return np.unique(np.linspace(0, n - 1, int(at_most)).round().astype(np.int64))


# -- numeric rollouts ----------------------------------------------------------------------------
Predict = Callable[[Array], Array]


def simulate(samples: RolloutSamples, predict: Predict, steps: int | None = None) -> Array:
    """Room temperature at every step end (N, K'), C, rolled out by ``predict`` (features
    (N, F) -> dT (N,)) with the measured heat, for the first K' = ``steps`` steps."""
    k = samples.steps if steps is None else int(steps)
    specs = samples.specs[:k]

    def advance(s: int, x: Array) -> Array:
        out: Array = predict(x[..., 0])[..., None]
        return out

    ends = stepping.run_steps(
        specs,
        samples.known[:, :k],
        samples.history_c[..., None],
        samples.heat_kwh[:, :k, None],
        advance,
    )
    return np.stack([e[..., 0] for e in ends], axis=1)
