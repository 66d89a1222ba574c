"""The catalogue of model forms, and how each is trained: one call for the CLI and the CV study.

=================  =======================================================  ==================
form               what                                                     trained on
=================  =======================================================  ==================
picnn-mpc          paper PICNN, convex along rollouts (Propositions 1, 2)    one-step loss
picnn-amos         paper PICNN, convex for one step only                     one-step loss
ficnn-mpc          paper FICNN, convex along rollouts                        one-step loss
ficnn-amos         paper FICNN, convex for one step only                     one-step loss
picnn-leak         leak to ambient and neighbour, lagged levels (``leak``)   K-step rollouts
picnn-stable       "leak" with f's temperature slope capped: stable          K-step rollouts
picnn-mass         "stable" with leaks to two mass means of past temperature K-step rollouts
armax              physics-informed linear ARX (``armax``)                   sign-constrained LS
=================  =======================================================  ==================

K is ``multistep.DEFAULT_ROLLOUT_STEPS`` (6 for 20 minutes) unless given; the paper's forms may
be trained on rollouts too (``rollout_steps`` > 1), the leak forms on one step (1).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.icnn import armax, multistep, training
from models.icnn import features as ft
from models.icnn import torch_icnn as icnn
from models.icnn.armax import ArxModel
from models.icnn.features import BaseGrid
from models.icnn.fit_loop import ProgressCallback
from models.icnn.leak import DEFAULT_SLOPE_CAP
from models.icnn.network import ICNN, LEAK_VARIANTS, Arch, Variant
from models.icnn.schema import FeatureSchema, levels_mass
from models.icnn.training import BoolArray

Array = NDArray[np.float64]
Model = ICNN | ArxModel

#: form name -> (arch, variant); "armax" is the linear baseline
FORMS: dict[str, tuple[str, str]] = {
    "picnn-mpc": ("picnn", "mpc"),
    "picnn-amos": ("picnn", "amos"),
    "ficnn-mpc": ("ficnn", "mpc"),
    "ficnn-amos": ("ficnn", "amos"),
    "picnn-leak": ("picnn", "leak"),
    "picnn-stable": ("picnn", "stable"),
    "picnn-mass": ("picnn", "mass"),
    "armax": ("armax", "physics"),
}
PAPER_FORMS: tuple[str, ...] = ("picnn-mpc", "picnn-amos", "ficnn-mpc", "ficnn-amos")
LEAK_FORMS: tuple[str, ...] = ("picnn-leak", "picnn-stable", "picnn-mass")

#: multi-step training defaults: batch size and Adam learning rate (docs/decisions.md)
ROLLOUT_BATCH_SIZE = 256
ROLLOUT_LR = 1e-2
#: rollout training takes at least this many Adam steps (more epochs where data are scarce)
MIN_ROLLOUT_OPTIMISER_STEPS = 1500


def form_name(arch: str, variant: str) -> str:
    """The catalogue name of (arch, variant); ValueError if there is none."""
    for name, parts in FORMS.items():
        if parts == (arch, variant):
            return name
    raise ValueError(f"no model form {arch}-{variant}; known: {sorted(FORMS)}")


def schema_of(name: str, step_minutes: int) -> FeatureSchema:
    """The feature schema form ``name`` reads at ``step_minutes``."""
    if name not in FORMS:
        raise ValueError(f"unknown model form {name!r}; known: {sorted(FORMS)}")
    if name == "armax":
        return levels_mass(step_minutes)
    arch, variant = FORMS[name]
    return icnn.Architecture.paper(_arch(arch), _variant(variant), step_minutes).schema


def default_rollout_steps(name: str, step_minutes: int) -> int:
    """K of the training loss: 1 for the paper's forms (as the paper), K-step for leak forms."""
    if name in LEAK_FORMS:
        return multistep.default_rollout_steps(step_minutes)
    return 1


@dataclass(frozen=True)
class FitSettings:
    """How to train (Table 1 for what is None).

    rollout_steps : K of the loss (None: ``default_rollout_steps``); lr, batch_size: None for
    the defaults of the loss (one-step: 3e-3 and 64, ``training.TrainingConfig``; rollouts:
    ROLLOUT_LR and ROLLOUT_BATCH_SIZE); slope_cap: the stable forms' cap (share of a + b).
    """

    epochs: int | None = None
    hidden: tuple[int, ...] | None = None
    beta_k: float | None = None
    lr: float | None = None
    batch_size: int | None = None
    seed: int = 0
    rollout_steps: int | None = None
    slope_cap: float = DEFAULT_SLOPE_CAP

    def __post_init__(self) -> None:
        if self.rollout_steps is not None and int(self.rollout_steps) < 1:
            raise ValueError(f"rollout_steps must be >= 1, got {self.rollout_steps}")
        if self.epochs is not None and int(self.epochs) < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")


@dataclass(frozen=True)
class MembersFit:
    """Models trained side by side, one per training mask.

    loss_history_k2 : shape (epochs, E) (empty for armax); n_train : training rows per member
    """

    name: str
    models: tuple[Model, ...]
    loss_history_k2: Array
    n_train: tuple[int, ...]
    rollout_steps: int
    architecture: icnn.Architecture | None
    seconds: float


def fit_members(
    name: str,
    grid: BaseGrid,
    step_minutes: int,
    train_masks: Sequence[BoolArray],
    settings: FitSettings | None = None,
    progress: ProgressCallback | None = None,
) -> MembersFit:
    """Train form ``name`` once per mask (members side by side), on windows inside the mask.

    Raises ValueError when a mask holds no complete training window.
    """
    if name not in FORMS:
        raise ValueError(f"unknown model form {name!r}; known: {sorted(FORMS)}")
    s = settings or FitSettings()
    start = time.perf_counter()
    if name == "armax":
        return _fit_armax(grid, step_minutes, train_masks, start)
    arch, variant = FORMS[name]
    architecture = icnn.Architecture.paper(
        _arch(arch),
        _variant(variant),
        step_minutes,
        hidden=s.hidden,
        beta_k=s.beta_k,
        epochs=s.epochs,
    )
    if variant in LEAK_VARIANTS:
        architecture = dataclasses.replace(architecture, slope_cap=s.slope_cap)
    k = (
        s.rollout_steps
        if s.rollout_steps is not None
        else default_rollout_steps(name, step_minutes)
    )
    if k == 1 and architecture.schema.name == "paper":
        samples = ft.training_samples(grid, step_minutes)
        rows = [training.rows_inside(samples, m) for m in train_masks]
        _check_rows(rows, name, step_minutes)
        config = training.TrainingConfig(
            lr=3e-3 if s.lr is None else s.lr,
            batch_size=64 if s.batch_size is None else s.batch_size,
            seed=s.seed,
        )
        ens = training.train_ensemble(
            architecture,
            samples.features,
            samples.target_k,
            rows,
            config=config,
            progress=progress,
            label=f"{name} {step_minutes}-min",
        )
        return MembersFit(
            name, ens.icnns, ens.loss_history_k2, tuple(int(r.size) for r in rows), 1,
            architecture, time.perf_counter() - start,
        )  # fmt: skip
    rollouts = multistep.rollout_samples(grid, step_minutes, architecture.schema, k)
    rows = [multistep.samples_inside(rollouts, m) for m in train_masks]
    _check_rows(rows, name, step_minutes)
    x1, t1 = rollouts.first_step()
    scalings = [training.scaling_of(x1[r], t1[r]) for r in rows]
    batch_size = ROLLOUT_BATCH_SIZE if s.batch_size is None else s.batch_size
    if s.epochs is None:
        batches = -(-max(r.size for r in rows) // batch_size)
        epochs = max(architecture.epochs, -(-MIN_ROLLOUT_OPTIMISER_STEPS // batches))
        architecture = dataclasses.replace(architecture, epochs=epochs)
    fit = multistep.train_rollout_ensemble(
        architecture,
        rollouts,
        rows,
        lr=ROLLOUT_LR if s.lr is None else s.lr,
        batch_size=batch_size,
        seed=s.seed,
        scalings=scalings,
        progress=progress,
        label=f"{name} {step_minutes}-min",
    )
    models = tuple(fit.module.to_numpy(e) for e in range(len(rows)))
    return MembersFit(
        name, models, fit.loss_history_k2, tuple(int(r.size) for r in rows), k, architecture,
        time.perf_counter() - start,
    )  # fmt: skip


def _fit_armax(
    grid: BaseGrid, step_minutes: int, train_masks: Sequence[BoolArray], start: float
) -> MembersFit:
    samples = multistep.rollout_samples(grid, step_minutes, levels_mass(step_minutes), 1)
    rows = [multistep.samples_inside(samples, m) for m in train_masks]
    _check_rows(rows, "armax", step_minutes)
    x1, t1 = samples.first_step()
    models = tuple(armax.fit_arx(x1[r], t1[r], step_minutes) for r in rows)
    return MembersFit(
        "armax", models, np.zeros((0, len(rows))), tuple(int(r.size) for r in rows), 1, None,
        time.perf_counter() - start,
    )  # fmt: skip


def _check_rows(rows: Sequence[NDArray[np.int64]], name: str, step_minutes: int) -> None:
    for e, r in enumerate(rows):
        if r.size == 0:
            raise ValueError(
                f"{name} {step_minutes}-min: no complete training window in the training data"
                + (f" of member {e}" if len(rows) > 1 else "")
            )


def _arch(text: str) -> Arch:
    if text == "ficnn":
        return "ficnn"
    return "picnn"


def _variant(text: str) -> Variant:
    for v in icnn.VARIANTS:
        if v == text:
            return v
    raise ValueError(f"unknown variant {text!r}")


@dataclass(frozen=True)
class TrainedModel:
    """One trained model with its metrics (``training.evaluate`` keys, ``train_one_step``, the
    one-step MSE on the training rows in K^2, and ``n_train``)."""

    name: str
    model: Model
    metrics: dict[str, float | int | None]
    loss_history_k2: Array
    rollout_steps: int
    architecture: icnn.Architecture | None
    seconds: float


def train_model(
    name: str,
    grid: BaseGrid,
    step_minutes: int,
    train_mask: BoolArray,
    settings: FitSettings | None = None,
    *,
    validation_mask: BoolArray | None = None,
    progress: ProgressCallback | None = None,
) -> TrainedModel:
    """Train one model of form ``name`` and evaluate it on ``validation_mask`` (if given)."""
    fit = fit_members(name, grid, step_minutes, [train_mask], settings, progress)
    model = fit.models[0]
    samples = training.one_step_samples(grid, model)
    train_rows = training.rows_inside(samples, np.asarray(train_mask, dtype=bool))
    metrics: dict[str, float | int | None] = {
        "train_one_step": training.one_step_metric(model, samples, train_rows)[0],
        "n_train": fit.n_train[0],
    }
    if validation_mask is not None and validation_mask.any():
        metrics.update(training.evaluate(model, grid, validation_mask))
    history = fit.loss_history_k2[:, 0] if fit.loss_history_k2.size else np.zeros(0)
    return TrainedModel(
        name, model, metrics, history, fit.rollout_steps, fit.architecture, fit.seconds
    )
