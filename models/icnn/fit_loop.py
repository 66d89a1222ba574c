"""The Adam epoch loop shared by the one-step and the K-step (rollout) trainers.

An ensemble of E members trains side by side, each member on its own rows. An epoch draws a
fresh order of every member's rows (a member with fewer rows than the largest draws the
difference again at random) and takes ``ceil(n_max / batch_size)`` Adam steps on the summed
member losses; the constrained weights are projected after every step. What the loss of a batch
is (one step, or a K-step rollout) is the caller's ``BatchLoss``; it is scaled by each member's
``output_scale_k``, and the loss history is reported in K^2.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from models.icnn.torch_icnn import DTYPE, IcnnEnsemble

Array = NDArray[np.float64]

#: Rows used to calibrate the output bias before training.
CALIBRATION_ROWS = 4096


@dataclass(frozen=True)
class EpochReport:
    """Progress after one epoch: mean training loss of every member in K^2, shape (E,)."""

    label: str
    epoch: int
    epochs: int
    loss_k2: Array
    elapsed_s: float


ProgressCallback = Callable[[EpochReport], None]
#: The scaled loss of every member on one batch: takes the batch's row indices (E, B) and
#: ``1 / output_scale_k`` (E,) in 1/K, returns the mean squared scaled error (E,).
BatchLoss = Callable[[Tensor, Tensor], Tensor]


def padded_permutation(
    rng: np.random.Generator, rows: NDArray[np.int64], n: int
) -> NDArray[np.int64]:
    """A random order of ``rows`` extended to length ``n`` by rows drawn again at random."""
    perm = rng.permutation(rows)
    if perm.size < n:
        perm = np.concatenate([perm, rng.choice(rows, size=n - perm.size)])
    return perm


def calibration_rows(
    rng: np.random.Generator, member_rows: Sequence[NDArray[np.int64]]
) -> NDArray[np.int64]:
    """``CALIBRATION_ROWS`` rows of each member drawn from ``rng``, shape (E, CALIBRATION_ROWS)."""
    return np.stack(
        [padded_permutation(rng, r, CALIBRATION_ROWS)[:CALIBRATION_ROWS] for r in member_rows]
    )


def run_epochs(
    module: IcnnEnsemble,
    member_rows: Sequence[NDArray[np.int64]],
    rng: np.random.Generator,
    batch_loss: BatchLoss,
    *,
    lr: float,
    batch_size: int,
    epochs: int,
    started_s: float,
    progress: ProgressCallback | None = None,
    label: str = "",
) -> Array:
    """Train ``module`` for ``epochs`` epochs in place; returns the loss history (epochs, E), K^2.

    ``rng`` draws the orders of the rows (continuing the caller's draws); ``started_s`` is the
    ``time.perf_counter()`` the elapsed time of the reports counts from.
    """
    inv_scale = 1.0 / module.output_scale_k.detach().clone()
    optimiser = torch.optim.Adam(module.parameters(), lr=lr)
    members = len(member_rows)
    n_max = max(r.size for r in member_rows)
    bs = int(batch_size)
    n_batches = -(-n_max // bs)
    history = np.zeros((epochs, members))
    for epoch in range(epochs):
        order = torch.from_numpy(
            np.stack([padded_permutation(rng, r, n_max) for r in member_rows])
        )
        running = torch.zeros(members, dtype=DTYPE)
        for k in range(n_batches):
            loss_e = batch_loss(order[:, k * bs : (k + 1) * bs], inv_scale)
            optimiser.zero_grad(set_to_none=True)
            torch.autograd.backward(loss_e.sum())
            optimiser.step()
            module.project_()
            running += loss_e.detach()
        history[epoch] = (running / n_batches).numpy() / inv_scale.numpy() ** 2
        if progress is not None:
            elapsed = time.perf_counter() - started_s
            progress(EpochReport(label, epoch + 1, epochs, history[epoch].copy(), elapsed))
    return history
