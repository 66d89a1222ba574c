"""Multi-step (K-step) training on the rollout windows of ``models.icnn.windows``.

The windows, :func:`rollout_samples` and the numeric :func:`simulate` live there (numpy only)
and are re-exported here. Multi-step training minimises
``mean_k ((T_hat_k - T_k) / sigma)^2`` (``sigma`` the member's ``output_scale_k``; reported in
K^2) in torch through ``stepping.run_steps``, the MPC's own loop and feature code, with the
gradient back through the whole rollout.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from models.icnn import stepping, torch_factory
from models.icnn import torch_icnn as icnn
from models.icnn.fit_loop import ProgressCallback, calibration_rows, run_epochs
from models.icnn.windows import Predict, RolloutSamples, rollout_samples, samples_inside, simulate

__all__ = ["DEFAULT_ROLLOUT_STEPS", "Predict", "RolloutFit", "RolloutSamples",
           "default_rollout_steps", "rollout_loss", "rollout_samples", "samples_inside",
           "simulate", "train_rollout_ensemble"]

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: K of the rollout loss by sampling time, when not given: 6 steps (2 h) for 20-minute models,
#: 2 steps (6 h) for 180-minute models
DEFAULT_ROLLOUT_STEPS: dict[int, int] = {20: 6, 180: 2}


def default_rollout_steps(step_minutes: int) -> int:
    return DEFAULT_ROLLOUT_STEPS.get(int(step_minutes), 2)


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
