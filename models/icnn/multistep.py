"""Rollout samples of one model, their numeric rollouts, and multi-step (K-step) training.

A rollout sample is a window of the measured data from which one model rolls out K steps: the
room temperature history its schema needs, the known columns of every step (weather, time, the
neighbour at the start), the measured heat of every step and the measured room temperature at
every step end. Validation metrics roll the models out on them; multi-step training minimises
``mean_k ((T_hat_k - T_k) / sigma)^2`` (``sigma`` the member's ``output_scale_k``; reported in
K^2) in torch through ``stepping.run_steps``, the MPC's own loop and feature code, with the
gradient back through the whole rollout.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from models.icnn import features as ft
from models.icnn import stepping, torch_factory
from models.icnn import torch_icnn as icnn
from models.icnn.features import BaseGrid
from models.icnn.fit_loop import ProgressCallback, calibration_rows, run_epochs
from models.icnn.masks import window_inside
from models.icnn.schema import FeatureSchema
from models.icnn.schema import known_columns as schema_known_columns

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: K of the rollout loss by sampling time, when not given: 6 steps (2 h) for 20-minute models,
#: 2 steps (6 h) for 180-minute models
DEFAULT_ROLLOUT_STEPS: dict[int, int] = {20: 6, 180: 2}


def default_rollout_steps(step_minutes: int) -> int:
    return DEFAULT_ROLLOUT_STEPS.get(int(step_minutes), 2)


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


# -- multi-step training -------------------------------------------------------------------------
@dataclass(frozen=True)
class RolloutFit:
    """A trained ensemble and its per-epoch training loss (epochs, E), K^2."""

    module: icnn.FICNN | icnn.PICNN
    loss_history_k2: Array
    seconds: float


def rollout_loss(
    module: icnn.FICNN | icnn.PICNN,
    specs: Sequence[stepping.StepSpec],
    known: torch.Tensor,
    history: torch.Tensor,
    heat: torch.Tensor,
    target: torch.Tensor,
    inv_scale: torch.Tensor,
) -> torch.Tensor:
    """Mean squared scaled error of the K predicted temperatures of each member, shape (E,).

    known (E, B, K, 7), history (E, B, H + 1), heat (E, B, K), target (E, B, K) in C.
    """

    def advance(s: int, x: torch.Tensor) -> torch.Tensor:
        change: torch.Tensor = module(x[..., 0])[..., None]
        return change

    ends = stepping.run_steps(specs, known, history[..., None], heat[..., None], advance)
    predicted: torch.Tensor = torch.cat(ends, dim=-1)  # (E, B, K)
    err = (predicted - target) * inv_scale[:, None, None]
    loss: torch.Tensor = (err * err).mean(dim=(1, 2))
    return loss


def train_rollout_ensemble(
    architecture: icnn.Architecture,
    samples: RolloutSamples,
    member_rows: Sequence[NDArray[np.int64]],
    *,
    lr: float,
    batch_size: int,
    seed: int,
    scalings: Sequence[tuple[Array, Array, float]],
    progress: ProgressCallback | None = None,
    label: str = "",
) -> RolloutFit:
    """Train E = len(member_rows) members on K-step rollouts of their own rows of ``samples``.

    ``scalings`` are each member's (input_mean, input_std, output_scale_k). An epoch is
    ``ceil(n_max / batch_size)`` Adam steps (rows drawn again where a member has fewer);
    constrained weights are projected after every step; ``progress`` hears of every epoch
    (``fit_loop.run_epochs``).
    """
    start = time.perf_counter()
    rows = [np.asarray(r, dtype=np.int64) for r in member_rows]
    if not rows or any(r.size == 0 for r in rows):
        raise ValueError("every ensemble member needs at least one training row")
    members = len(rows)
    module = torch_factory.build(
        architecture,
        members=members,
        input_mean=np.stack([s[0] for s in scalings]),
        input_std=np.stack([s[1] for s in scalings]),
        output_scale_k=np.array([s[2] for s in scalings]),
        seed=seed,
    )
    rng = np.random.default_rng(seed)
    x1, t1 = samples.first_step()
    calib = calibration_rows(rng, rows)
    module.calibrate_output_(torch.from_numpy(x1[calib]), torch.from_numpy(t1[calib]))
    module.project_()
    known = torch.from_numpy(samples.known)
    history = torch.from_numpy(samples.history_c)
    heat = torch.from_numpy(samples.heat_kwh)
    target = torch.from_numpy(samples.target_c)
    specs = samples.specs

    def batch_loss(idx: torch.Tensor, inv_scale: torch.Tensor) -> torch.Tensor:
        return rollout_loss(
            module, specs, known[idx], history[idx], heat[idx], target[idx], inv_scale
        )

    loss_history = run_epochs(
        module,
        rows,
        rng,
        batch_loss,
        lr=lr,
        batch_size=batch_size,
        epochs=int(architecture.epochs),
        started_s=start,
        progress=progress,
        label=label,
    )
    return RolloutFit(module, loss_history, time.perf_counter() - start)
