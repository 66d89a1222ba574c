"""The paper's cross-validation study (section 3.2, Figure 5), of the paper's four networks and
of the leak forms and the linear baseline next to them.

Folds: 12 calendar months (UTC) of the data (the 12 consecutive months with the most data where
there are more; 12 folds of equal length where there are fewer: ``Folds.kind``). Each repeat
draws 3 validation folds at random, the same draw for every network, and trains on the other 9,
every form as ``forms`` trains it. For every network and repeat: the MSE in K^2 of the room
temperature at the end of the horizon over every rollout of the validation folds, driven by the
measured heat and weather.

=========  ===========================================  =========================================
metric     paper's networks (picnn/ficnn, mpc/amos)      leak forms, armax
=========  ===========================================  =========================================
1h         20-minute model, 3 steps                      20-minute model, 3 steps
6h         180-minute model, 2 steps (the paper's)       20-minute model, 18 steps
24h        20-minute model, 72 steps                     20-minute model, 72 steps
24h_180    180-minute model, 8 steps                     --
=========  ===========================================  =========================================

Training samples lie wholly inside training folds, validation rollouts wholly inside validation
folds. The repeats of one network and sampling time are one ensemble, trained in one loop; the
ensembles are spread over ``workers`` processes.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import queue as queue_mod
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from models.icnn import forms
from models.icnn import torch_icnn as icnn
from models.icnn.features import BaseGrid
from models.icnn.fit_loop import EpochReport, ProgressCallback
from models.icnn.training import (
    BoolArray,
    multi_step_metric,
    one_step_metric,
    one_step_samples,
    rows_inside,
)
from models.timebase import format_utc

log = logging.getLogger(__name__)

#: the paper's networks in the order of its Figure 5, then the leak forms and the baseline
NETWORKS: tuple[str, ...] = (*forms.PAPER_FORMS, *forms.LEAK_FORMS, "armax")
#: metric label -> (horizon minutes, sampling time of the model evaluated for it), per family
PAPER_METRICS: dict[str, tuple[int, int]] = {
    "1h": (60, 20),
    "6h": (360, 180),
    "24h": (1440, 20),
    "24h_180": (1440, 180),
}
ONE_MODEL_METRICS: dict[str, tuple[int, int]] = {"1h": (60, 20), "6h": (360, 20), "24h": (1440, 20)}
METRIC_ORDER: tuple[str, ...] = ("1h", "6h", "24h", "24h_180")


def metrics_of(network: str) -> dict[str, tuple[int, int]]:
    """The metrics of a network: label -> (horizon minutes, model sampling time)."""
    return PAPER_METRICS if network in forms.PAPER_FORMS else ONE_MODEL_METRICS


@dataclass(frozen=True)
class Folds:
    """Contiguous folds of the base grid.

    kind : "calendar-months" or "equal-length"
    labels : one per fold ("2025-03" for a month, "fold 1" otherwise)
    fold_of : shape (n,), fold of each grid index, -1 where the index is in no fold
    """

    kind: Literal["calendar-months", "equal-length"]
    labels: tuple[str, ...]
    fold_of: NDArray[np.int64]

    def mask(self, chosen: Sequence[int]) -> BoolArray:
        """Grid indices that belong to one of the ``chosen`` folds."""
        return np.isin(self.fold_of, np.asarray(list(chosen), dtype=np.int64))

    def describe(self, grid: BaseGrid) -> dict[str, Any]:
        """JSON-ready description: kind, labels, UTC ranges and grid points per fold."""
        t = grid.time_s
        ranges = []
        for k in range(len(self.labels)):
            idx = np.flatnonzero(self.fold_of == k)
            ranges.append(
                [format_utc(t[idx[0]]), format_utc(t[idx[-1]])] if idx.size else [None, None]
            )
        return {
            "kind": self.kind,
            "labels": list(self.labels),
            "ranges": ranges,
            "grid_points": [
                int(np.count_nonzero(self.fold_of == k)) for k in range(len(self.labels))
            ],
        }


def make_folds(grid: BaseGrid, n_folds: int = 12) -> Folds:
    """Calendar-month folds, or equal-length folds when the data span fewer months."""
    if int(n_folds) < 2:
        raise ValueError(f"n_folds must be >= 2, got {n_folds}")
    valid = np.isfinite(grid.room_temperature_c)
    if not valid.any():
        raise ValueError("no room temperature in the data: cannot form folds")
    month = grid.time_s.astype("datetime64[s]").astype("datetime64[M]").astype(np.int64)
    months = np.unique(month[valid])
    if months[-1] - months[0] + 1 >= n_folds:
        counts = {int(m): int(np.count_nonzero(valid & (month == m))) for m in months}
        best = max(
            range(int(months[0]), int(months[-1]) - n_folds + 2),
            key=lambda k: sum(counts.get(k + i, 0) for i in range(n_folds)),
        )
        fold_of = np.where((month >= best) & (month < best + n_folds), month - best, -1)
        labels = tuple(str(np.datetime64(best + i, "M")) for i in range(n_folds))
        return Folds("calendar-months", labels, fold_of.astype(np.int64))
    idx = np.flatnonzero(valid)
    first, last = int(idx[0]), int(idx[-1]) + 1
    edges = np.linspace(first, last, n_folds + 1).round().astype(np.int64)
    fold_of = np.full(len(grid), -1, dtype=np.int64)
    for k in range(n_folds):
        fold_of[edges[k] : edges[k + 1]] = k
    return Folds("equal-length", tuple(f"fold {k + 1}" for k in range(n_folds)), fold_of)


@dataclass(frozen=True)
class CvSettings:
    """Settings of the study (paper: 12 folds, 3 for validation, 100 repeats); results do not depend
    on ``workers``.

    epochs_scale : multiplies the Table 1 epochs (at least 1 epoch)
    workers : processes that train ensembles side by side ("spawn": a script that calls
        ``cross_validate`` with workers > 1 needs the ``if __name__ == "__main__":`` guard)
    max_eval_starts : caps the validation rollouts per model (evenly spaced), None for all
    rollout_steps : overrides K of the leak forms' training loss
    """

    repeats: int = 10
    seed: int = 0
    epochs_scale: float = 1.0
    lr: float = 3e-3
    batch_size: int = 64
    n_folds: int = 12
    n_validation: int = 3
    networks: tuple[str, ...] = NETWORKS
    workers: int = 1
    max_eval_starts: int | None = None
    rollout_steps: int | None = None

    def __post_init__(self) -> None:
        if int(self.repeats) < 1:
            raise ValueError(f"repeats must be >= 1, got {self.repeats}")
        if not (self.epochs_scale > 0):
            raise ValueError(f"epochs_scale must be positive, got {self.epochs_scale}")
        if not 1 <= self.n_validation < self.n_folds:
            raise ValueError(
                f"n_validation must be in [1, n_folds), got {self.n_validation} of {self.n_folds}"
            )
        for name in self.networks:
            if name not in NETWORKS:
                raise ValueError(f"unknown network {name!r}; expected one of {NETWORKS}")
        if int(self.workers) < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")

    def epochs(self, step_minutes: int) -> int:
        return max(1, round(icnn.TABLE_1[step_minutes][2] * self.epochs_scale))

    def fit_settings(self, network: str, step_minutes: int, seed: int) -> forms.FitSettings:
        """How ``network`` is trained in the study (one-step: the lr and batch size given)."""
        one_step = network in forms.PAPER_FORMS and self.rollout_steps is None
        return forms.FitSettings(
            epochs=self.epochs(step_minutes),
            lr=self.lr if one_step else None,
            batch_size=self.batch_size if one_step else None,
            seed=seed,
            rollout_steps=None if network in forms.PAPER_FORMS else self.rollout_steps,
        )


@dataclass(frozen=True)
class _Job:
    """One ensemble: a network at one sampling time, one member per repeat."""

    network: str
    step_minutes: int
    metrics: tuple[str, ...]
    settings: forms.FitSettings
    grid: BaseGrid
    train_masks: tuple[BoolArray, ...]
    validation_masks: tuple[BoolArray, ...]
    max_eval_starts: int | None

    @property
    def label(self) -> str:
        return f"{self.network} {self.step_minutes}-min"


@dataclass(frozen=True)
class _JobResult:
    network: str
    step_minutes: int
    runs: dict[str, tuple[float | None, ...]]
    one_step: tuple[float | None, ...]
    n_train: tuple[int, ...]
    n_rollouts: dict[str, tuple[int, ...]]
    rollout_steps: int
    seconds: float


def _run_job(job: _Job, events: Any = None, progress: ProgressCallback | None = None) -> _JobResult:
    """Train the ensemble of one job and evaluate every member on its validation folds."""
    start = time.perf_counter()

    def report(event: EpochReport) -> None:
        if events is not None:
            events.put(event)
        if progress is not None:
            progress(event)

    fit = forms.fit_members(
        job.network, job.grid, job.step_minutes, job.train_masks, job.settings, report
    )
    table = metrics_of(job.network)
    runs: dict[str, list[float | None]] = {m: [] for m in job.metrics}
    counts: dict[str, list[int]] = {m: [] for m in job.metrics}
    one = []
    samples = one_step_samples(job.grid, fit.models[0])
    for model, mask in zip(fit.models, job.validation_masks, strict=True):
        for metric in job.metrics:
            mse, count = multi_step_metric(
                model, job.grid, table[metric][0], mask, max_starts=job.max_eval_starts
            )
            runs[metric].append(mse)
            counts[metric].append(count)
        one.append(one_step_metric(model, samples, rows_inside(samples, mask))[0])
    return _JobResult(
        network=job.network,
        step_minutes=job.step_minutes,
        runs={m: tuple(v) for m, v in runs.items()},
        one_step=tuple(one),
        n_train=fit.n_train,
        n_rollouts={m: tuple(v) for m, v in counts.items()},
        rollout_steps=fit.rollout_steps,
        seconds=time.perf_counter() - start,
    )


def _worker_init() -> None:
    torch.set_num_threads(1)


def stats(values: Sequence[float | None]) -> dict[str, Any]:
    """median, iqr (q75 - q25), min, max of the finite values, and the runs themselves."""
    finite = np.array([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    runs = [None if v is None or not np.isfinite(v) else float(v) for v in values]
    if finite.size == 0:
        return {"median": None, "iqr": None, "min": None, "max": None, "runs": runs}
    q25, q50, q75 = np.percentile(finite, [25, 50, 75])
    return {
        "median": float(q50),
        "iqr": float(q75 - q25),
        "min": float(finite.min()),
        "max": float(finite.max()),
        "runs": runs,
    }


@dataclass(frozen=True)
class CvResult:
    """Outcome of the study: per network and metric one MSE (K^2) per repeat.

    one_step, n_train and rollout_steps are per network and sampling time ("20min", "180min").
    """

    settings: CvSettings
    folds: dict[str, Any]
    splits: tuple[tuple[int, ...], ...]
    runs: dict[str, dict[str, tuple[float | None, ...]]]
    one_step: dict[str, dict[str, tuple[float | None, ...]]]
    n_train: dict[str, dict[str, tuple[int, ...]]]
    n_rollouts: dict[str, dict[str, tuple[int, ...]]]
    rollout_steps: dict[str, dict[str, int]]
    durations_s: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        """The ``cv.json`` document of ``icnn-mpc cv`` (README.md, Usage), with folds, splits and
        durations."""
        s = self.settings
        labels = self.folds["labels"]
        steps_used = sorted({st for n in self.runs for _, st in metrics_of(n).values()})
        return {
            "networks": {
                name: {metric: stats(v) for metric, v in metrics.items()}
                for name, metrics in self.runs.items()
            },
            "one_step": {
                name: {step: stats(v) for step, v in by_step.items()}
                for name, by_step in self.one_step.items()
            },
            "unit": "K^2",
            "repeats": s.repeats,
            "seed": s.seed,
            "folds": self.folds,
            "splits": [
                {
                    "validation": [labels[k] for k in split],
                    "training": [labels[k] for k in range(len(labels)) if k not in split],
                }
                for split in self.splits
            ],
            "evaluation": {
                metric: {
                    "step_minutes": step,
                    "steps": minutes // step,
                    "max_starts": s.max_eval_starts,
                }
                for metric, (minutes, step) in PAPER_METRICS.items()
            },
            "evaluation_by_network": {
                name: {
                    metric: {"step_minutes": step, "steps": minutes // step}
                    for metric, (minutes, step) in metrics_of(name).items()
                }
                for name in self.runs
            },
            "training": {
                "epochs": {f"{step}min": s.epochs(step) for step in steps_used},
                "hidden": {f"{step}min": list(icnn.TABLE_1[step][0]) for step in steps_used},
                "beta_k": {f"{step}min": icnn.TABLE_1[step][1] for step in steps_used},
                "lr": s.lr,
                "batch_size": s.batch_size,
                "rollout_lr": forms.ROLLOUT_LR,
                "rollout_batch_size": forms.ROLLOUT_BATCH_SIZE,
                "epochs_scale": s.epochs_scale,
                "rollout_steps": self.rollout_steps,
                "samples": self.n_train,
            },
            "rollouts": self.n_rollouts,
            "durations_s": self.durations_s,
        }


def _jobs(
    grid: BaseGrid, settings: CvSettings, folds: Folds, splits: Sequence[tuple[int, ...]]
) -> list[_Job]:
    every = range(len(folds.labels))
    train_masks = tuple(folds.mask([k for k in every if k not in s]) for s in splits)
    validation_masks = tuple(folds.mask(s) for s in splits)
    jobs = []
    for k, name in enumerate(settings.networks):
        by_step: dict[int, list[str]] = {}
        for metric, (_, step) in metrics_of(name).items():
            by_step.setdefault(step, []).append(metric)
        for step, metrics in by_step.items():
            seed = settings.seed * 1000 + 10 * k + (1 if step == 180 else 0)
            jobs.append(
                _Job(
                    name,
                    step,
                    tuple(metrics),
                    settings.fit_settings(name, step, seed),
                    grid,
                    train_masks,
                    validation_masks,
                    settings.max_eval_starts,
                )
            )
    # the slowest first (rollout training, then the 20-minute PICNNs), so workers end together
    jobs.sort(
        key=lambda j: (
            j.network not in forms.LEAK_FORMS,
            j.network == "armax",
            j.step_minutes != 20,
            not j.network.startswith("picnn"),
        )
    )
    return jobs


def _run_parallel(
    jobs: Sequence[_Job], workers: int, progress: ProgressCallback | None
) -> list[_JobResult]:
    ctx = mp.get_context("spawn")
    results: list[_JobResult] = []
    with ctx.Manager() as manager:
        events = manager.Queue()
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init) as pool:
            pending: set[Future[_JobResult]] = {pool.submit(_run_job, j, events) for j in jobs}
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                _drain(events, progress)
                results.extend(f.result() for f in done)
            _drain(events, progress)
    return results


def _drain(events: Any, progress: ProgressCallback | None) -> None:
    while True:
        try:
            event = events.get_nowait()
        except queue_mod.Empty:
            return
        if progress is not None:
            progress(event)


def cross_validate(
    grid: BaseGrid, settings: CvSettings | None = None, progress: ProgressCallback | None = None
) -> CvResult:
    """Run the study on ``grid`` (see the module docstring)."""
    s = settings or CvSettings()
    start = time.perf_counter()
    folds = make_folds(grid, s.n_folds)
    rng = np.random.default_rng(s.seed)
    splits = tuple(
        tuple(sorted(int(k) for k in rng.choice(s.n_folds, s.n_validation, replace=False)))
        for _ in range(s.repeats)
    )
    jobs = _jobs(grid, s, folds, splits)
    if s.workers > 1:
        results = _run_parallel(jobs, min(s.workers, len(jobs)), progress)
    else:
        results = [_run_job(j, progress=progress) for j in jobs]
    runs: dict[str, dict[str, tuple[float | None, ...]]] = {n: {} for n in s.networks}
    one: dict[str, dict[str, tuple[float | None, ...]]] = {n: {} for n in s.networks}
    n_train: dict[str, dict[str, tuple[int, ...]]] = {n: {} for n in s.networks}
    n_roll: dict[str, dict[str, tuple[int, ...]]] = {n: {} for n in s.networks}
    k_steps: dict[str, dict[str, int]] = {n: {} for n in s.networks}
    durations: dict[str, float] = {}
    for r in results:
        step = f"{r.step_minutes}min"
        runs[r.network].update(r.runs)
        n_roll[r.network].update(r.n_rollouts)
        one[r.network][step] = r.one_step
        n_train[r.network][step] = r.n_train
        k_steps[r.network][step] = r.rollout_steps
        durations[f"{r.network} {step}"] = r.seconds
    for name in s.networks:
        runs[name] = {m: runs[name][m] for m in METRIC_ORDER if m in runs[name]}
        n_roll[name] = {m: n_roll[name][m] for m in METRIC_ORDER if m in n_roll[name]}
    durations["total"] = time.perf_counter() - start
    return CvResult(
        settings=s,
        folds=folds.describe(grid),
        splits=splits,
        runs=runs,
        one_step=one,
        n_train=n_train,
        n_rollouts=n_roll,
        rollout_steps=k_steps,
        durations_s=durations,
    )
