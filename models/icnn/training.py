"""Fitting ICNNs (one model, or an ensemble of independent members) and validating them.

Training minimises the one-step MSE of dT with Adam in mini-batches, each member on its own
rows only (``train_ensemble``), on the target scaled by the member's ``output_scale_k``; losses
are reported in K^2. Validation metrics (``evaluate``) are MSEs in K^2 of the room temperature,
driven by the measured heat and weather: ``one_step`` (one step of the model), and at the end of
a rollout of ``1h``, ``6h`` and ``24h`` (:data:`HORIZONS_MIN`) where the model's step divides
the horizon. Only samples and rollouts whose whole window (history, horizon, target) lies inside
the evaluation mask count, and training samples lie inside the training mask, so no measurement
is on both sides.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from models.icnn import features as ft
from models.icnn import multistep, torch_factory, windows
from models.icnn import torch_icnn as icnn
from models.icnn.features import BaseGrid, TrainingSamples
from models.icnn.fit_loop import ProgressCallback, calibration_rows, run_epochs
from models.icnn.masks import window_inside
from models.icnn.model import StepModel
from models.icnn.network import ICNN, Arch, Variant
from models.icnn.schema import FeatureSchema

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Multi-step metrics: label -> horizon in minutes.
HORIZONS_MIN: dict[str, int] = {"1h": 60, "6h": 360, "24h": 1440}


@dataclass(frozen=True)
class TrainingConfig:
    """Optimiser settings: Adam learning rate, mini-batch size, seed of init and shuffling."""

    lr: float = 3e-3
    batch_size: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.lr > 0):
            raise ValueError(f"lr must be positive, got {self.lr}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")


@dataclass(frozen=True)
class EnsembleFit:
    """Trained ensemble: the torch module, each member as numpy network, training losses.

    loss_history_k2 : shape (epochs, E), mean training loss of each epoch, K^2
    train_mse_k2 : shape (E,), one-step MSE of the final networks on their training rows, K^2
    n_train : shape (E,), training rows of each member
    """

    architecture: icnn.Architecture
    module: icnn.FICNN | icnn.PICNN
    icnns: tuple[ICNN, ...]
    loss_history_k2: Array
    train_mse_k2: Array
    n_train: NDArray[np.int64]
    seconds: float


@dataclass(frozen=True)
class FitResult:
    """One trained model (``fit``): torch module, numpy network and metrics.

    metrics : "train_one_step" (K^2) and, with validation data, the ``evaluate`` metrics
    """

    architecture: icnn.Architecture
    module: icnn.FICNN | icnn.PICNN
    icnn: ICNN
    metrics: dict[str, float | int | None]
    loss_history_k2: Array
    seconds: float


def scaling_of(features: Array, target_k: Array) -> tuple[Array, Array, float]:
    """(input_mean, input_std, output_scale_k) of training rows; a constant column gets std 1."""
    mean = features.mean(axis=0)
    std = features.std(axis=0)
    std = np.where(std > 1e-9 * np.maximum(1.0, np.abs(mean)), std, 1.0)
    scale = float(target_k.std())
    return mean, std, scale if scale > 1e-9 else 1.0


def train_ensemble(
    architecture: icnn.Architecture,
    features: Array,
    target_k: Array,
    member_rows: Sequence[NDArray[np.int64]],
    *,
    config: TrainingConfig | None = None,
    progress: ProgressCallback | None = None,
    label: str = "",
) -> EnsembleFit:
    """Train E = len(member_rows) independent networks, member e on ``features[member_rows[e]]``.

    features : shape (N, F), raw features in the order of ``architecture.schema``
    target_k : shape (N,), dT over one step, K
    member_rows : E integer arrays of row indices into ``features``

    Every member gets its own scaling (from its rows), initialisation and shuffling; the epochs are
    those of ``fit_loop.run_epochs``.
    """
    cfg = config or TrainingConfig()
    x = np.asarray(features, dtype=np.float64)
    t = np.asarray(target_k, dtype=np.float64)
    n_features = architecture.schema.n_features
    if x.ndim != 2 or x.shape[1] != n_features or t.shape != (x.shape[0],):
        raise ValueError(
            f"expected features (N, {n_features}) and target (N,), got {x.shape}, {t.shape}"
        )
    rows = [np.asarray(r, dtype=np.int64) for r in member_rows]
    if not rows or any(r.size == 0 for r in rows):
        raise ValueError("every ensemble member needs at least one training row")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(t))):
        raise ValueError("features and target must be finite (drop missing samples first)")
    start = time.perf_counter()
    members = len(rows)
    scalings = [scaling_of(x[r], t[r]) for r in rows]
    module = torch_factory.build(
        architecture,
        members=members,
        input_mean=np.stack([s[0] for s in scalings]),
        input_std=np.stack([s[1] for s in scalings]),
        output_scale_k=np.array([s[2] for s in scalings]),
        seed=cfg.seed,
    )
    rng = np.random.default_rng(cfg.seed)
    x_t, t_t = torch.from_numpy(x), torch.from_numpy(t)
    calib = calibration_rows(rng, rows)
    module.calibrate_output_(x_t[calib], t_t[calib])

    def batch_loss(idx: Tensor, inv_scale: Tensor) -> Tensor:
        err = (module(x_t[idx]) - t_t[idx]) * inv_scale[:, None]
        loss: Tensor = (err * err).mean(dim=1)
        return loss

    history = run_epochs(
        module,
        rows,
        rng,
        batch_loss,
        lr=cfg.lr,
        batch_size=cfg.batch_size,
        epochs=int(architecture.epochs),
        started_s=start,
        progress=progress,
        label=label,
    )
    nets = tuple(module.to_numpy(e) for e in range(members))
    train_mse = np.array(
        [float(np.mean((n.predict(x[r]) - t[r]) ** 2)) for n, r in zip(nets, rows, strict=True)]
    )
    return EnsembleFit(
        architecture=architecture,
        module=module,
        icnns=nets,
        loss_history_k2=history,
        train_mse_k2=train_mse,
        n_train=np.array([r.size for r in rows], dtype=np.int64),
        seconds=time.perf_counter() - start,
    )


# -- masks and windows -----------------------------------------------------------------------------
def sample_window(step_minutes: int) -> tuple[int, int]:
    """(before, after) base periods that a training sample at index j reads: j-3m .. j+m."""
    m = ft.periods_of(step_minutes)
    return ft.HISTORY_PERIODS_PER_STEP * m, m


def rows_inside(samples: TrainingSamples, mask: BoolArray) -> NDArray[np.int64]:
    """Indices of the samples whose whole window lies inside ``mask`` (base-grid booleans)."""
    before, after = sample_window(samples.step_minutes)
    if samples.history_periods is not None:
        before = samples.history_periods
    return np.flatnonzero(window_inside(mask, samples.start_index, before, after))


def time_split(n: int, validation_fraction: float) -> tuple[BoolArray, BoolArray]:
    """(train, validation) masks of n grid points: the last fraction of the time is validation."""
    if not 0.0 <= validation_fraction < 1.0:
        raise ValueError(f"validation_fraction must be in [0, 1), got {validation_fraction}")
    split = round(n * (1.0 - validation_fraction))
    idx = np.arange(n)
    return idx < split, idx >= split


# -- evaluation --------------------------------------------------------------------------------
def horizon_steps(step_minutes: int, horizon_minutes: int) -> int | None:
    """Steps of ``step_minutes`` in the horizon, or None when it does not divide it."""
    if horizon_minutes % step_minutes:
        return None
    return horizon_minutes // step_minutes


def multi_step_metric(
    model: StepModel,
    grid: BaseGrid,
    horizon_minutes: int,
    mask: BoolArray | None = None,
    *,
    max_starts: int | None = None,
) -> tuple[float | None, int]:
    """MSE (K^2) at the end of a rollout of ``horizon_minutes`` and the number of rollouts.

    Rollouts start at every grid index whose window (history .. horizon end) holds every value
    and lies inside ``mask``; with ``max_starts``, at most that many, evenly spaced. None when
    there is none or the model's step does not divide the horizon.
    """
    steps = horizon_steps(model.step_minutes, horizon_minutes)
    if steps is None:
        return None, 0
    samples = multistep.rollout_samples(grid, model.step_minutes, model.schema, steps)
    rows = np.arange(samples.size) if mask is None else multistep.samples_inside(samples, mask)
    rows = rows[windows.evenly_spaced(rows.size, max_starts)]
    if rows.size == 0:
        return None, 0
    chosen = samples.subset(rows)
    predicted = multistep.simulate(chosen, model.predict)
    err = predicted[:, -1] - chosen.target_c[:, -1]
    return float(np.mean(err**2)), int(rows.size)


def one_step_metric(
    model: StepModel, samples: TrainingSamples, rows: NDArray[np.int64]
) -> tuple[float | None, int]:
    """One-step MSE (K^2) of ``model`` on ``samples`` rows ``rows``, and the count."""
    if rows.size == 0:
        return None, 0
    pred = model.predict(samples.features[rows])
    return float(np.mean((pred - samples.target_k[rows]) ** 2)), int(rows.size)


def one_step_samples(grid: BaseGrid, model: StepModel) -> TrainingSamples:
    """One-step samples in the model's schema (eq. 9 for the paper's, levels otherwise)."""
    return samples_of(grid, model.step_minutes, model.schema)


def samples_of(grid: BaseGrid, step_minutes: int, schema: FeatureSchema) -> TrainingSamples:
    """One-step samples of ``schema`` at every grid index where all values exist."""
    if schema.name == "paper":
        return ft.training_samples(grid, step_minutes)
    one = multistep.rollout_samples(grid, step_minutes, schema, 1)
    x, t = one.first_step()
    return TrainingSamples(
        features=x,
        target_k=t,
        start_index=one.start_index,
        step_minutes=step_minutes,
        n_candidates=one.n_candidates,
        n_dropped=one.n_dropped,
        history_periods=one.window[0],
    )


def evaluate(
    model: StepModel,
    grid: BaseGrid,
    mask: BoolArray | None = None,
    *,
    max_starts: int | None = None,
) -> dict[str, float | int | None]:
    """Validation metrics of one model on ``grid`` restricted to ``mask`` (see module docstring).

    Keys: ``one_step`` and ``one_step_count``, and for each defined horizon label (``1h``,
    ``6h``, ``24h``) the MSE and ``<label>_count``; MSE in K^2, None where there is no sample.
    """
    m = np.ones(len(grid), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != (len(grid),):
        raise ValueError(f"mask: expected shape ({len(grid)},), got {m.shape}")
    samples = one_step_samples(grid, model)
    out: dict[str, float | int | None] = {}
    out["one_step"], out["one_step_count"] = one_step_metric(
        model, samples, rows_inside(samples, m)
    )
    for label, minutes in HORIZONS_MIN.items():
        if horizon_steps(model.step_minutes, minutes) is None:
            continue
        out[label], out[f"{label}_count"] = multi_step_metric(
            model, grid, minutes, m, max_starts=max_starts
        )
    return out


# -- one model ----------------------------------------------------------------------------------
def fit(
    samples: TrainingSamples,
    arch: Arch,
    variant: Variant,
    step_minutes: int | None = None,
    *,
    epochs: int | None = None,
    hidden: Sequence[int] | None = None,
    beta_k: float | None = None,
    lr: float = 3e-3,
    batch_size: int = 64,
    seed: int = 0,
    rows: NDArray[np.int64] | None = None,
    progress: ProgressCallback | None = None,
    validation: tuple[BaseGrid, BoolArray] | None = None,
) -> FitResult:
    """Train one network on one-step samples (Table 1 defaults for what is not given).

    samples : training pairs of one sampling time (``models.icnn.features.training_samples``)
    arch, variant : "ficnn" / "picnn" and "mpc" / "amos"
    step_minutes : must equal ``samples.step_minutes`` when given
    rows : the sample rows to train on (default: all)
    validation : (grid, mask) to compute ``evaluate`` metrics on after training

    Returns a FitResult, metrics ``train_one_step`` (K^2), ``n_train`` and the validation metrics.
    """
    if step_minutes is not None and int(step_minutes) != samples.step_minutes:
        raise ValueError(
            f"step_minutes={step_minutes} but the samples are of {samples.step_minutes} minutes"
        )
    architecture = icnn.Architecture.paper(
        arch, variant, samples.step_minutes, hidden=hidden, beta_k=beta_k, epochs=epochs
    )
    use = np.arange(samples.target_k.size) if rows is None else np.asarray(rows, dtype=np.int64)
    if use.size == 0:
        raise ValueError("no training samples (all dropped, or none inside the training data)")
    result = train_ensemble(
        architecture,
        samples.features,
        samples.target_k,
        [use],
        config=TrainingConfig(lr=lr, batch_size=batch_size, seed=seed),
        progress=progress,
        label=architecture.name,
    )
    metrics: dict[str, float | int | None] = {
        "train_one_step": float(result.train_mse_k2[0]),
        "n_train": int(use.size),
    }
    if validation is not None:
        grid, mask = validation
        metrics.update(evaluate(result.icnns[0], grid, mask))
    return FitResult(
        architecture=architecture,
        module=result.module,
        icnn=result.icnns[0],
        metrics=metrics,
        loss_history_k2=result.loss_history_k2[:, 0],
        seconds=result.seconds,
    )
