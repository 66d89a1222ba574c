"""The paper's cross-validation study (section 3.2, Figure 5) of the four networks.

Folds: 12 calendar months (UTC) of the data; with more than 12 months the 12 consecutive
months with the most data are used, with fewer the data are cut into 12 folds of equal length
(``Folds.kind`` says which). Each repeat draws 3 validation folds at random (the same draw for
every network, so the networks are compared on the same splits) and trains on the other 9.

For every network (ficnn-mpc, ficnn-amos, picnn-mpc, picnn-amos) and repeat, a 20-minute model
gives the "1h" MSE (3 steps) and a 180-minute model the "6h" MSE (2 steps), both in K^2 of the
room temperature at the end of the horizon, over every rollout of the validation folds (none is
subsampled unless ``max_eval_starts`` is set). Training samples lie wholly inside training
folds and validation rollouts wholly inside validation folds.

Speed: the repeats of one network and sampling time are one ensemble (``train_ensemble``),
trained in one loop; the eight ensembles are spread over ``workers`` processes.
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

from models.icnn import features as ft
from models.icnn import torch_icnn as icnn
from models.icnn.features import BaseGrid
from models.icnn.network import Arch, Variant
from models.icnn.training import (
    HORIZONS_MIN,
    BoolArray,
    EpochReport,
    ProgressCallback,
    TrainingConfig,
    multi_step_metric,
    one_step_metric,
    rows_inside,
    train_ensemble,
)
from models.timebase import format_utc

log = logging.getLogger(__name__)

#: network name -> (arch, variant), in the order of the paper's Figure 5
NETWORK_PARTS: dict[str, tuple[Arch, Variant]] = {
    "picnn-mpc": ("picnn", "mpc"),
    "picnn-amos": ("picnn", "amos"),
    "ficnn-mpc": ("ficnn", "mpc"),
    "ficnn-amos": ("ficnn", "amos"),
}
NETWORKS: tuple[str, ...] = tuple(NETWORK_PARTS)
#: metric label -> sampling time of the model that is evaluated for it
METRIC_STEP_MINUTES: dict[str, int] = {"1h": 20, "6h": 180}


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
    """Settings of the study (paper: 12 folds, 3 for validation, 100 repeats).

    epochs_scale multiplies the Table 1 epochs (at least 1 epoch); workers is the number of
    processes that train ensembles side by side (started with "spawn": a script that calls
    ``cross_validate`` with workers > 1 needs the ``if __name__ == "__main__":`` guard);
    max_eval_starts caps the validation rollouts per model (evenly spaced), None for all.
    Results do not depend on workers.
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


@dataclass(frozen=True)
class _Job:
    """One ensemble: a network at one sampling time, one member per repeat."""

    network: str
    metric: str
    architecture: icnn.Architecture
    config: TrainingConfig
    grid: BaseGrid
    train_masks: tuple[BoolArray, ...]
    validation_masks: tuple[BoolArray, ...]
    max_eval_starts: int | None

    @property
    def label(self) -> str:
        return f"{self.network} {self.architecture.step_minutes}-min"


@dataclass(frozen=True)
class _JobResult:
    network: str
    metric: str
    runs: tuple[float | None, ...]
    one_step: tuple[float | None, ...]
    n_train: tuple[int, ...]
    n_rollouts: tuple[int, ...]
    seconds: float


def _run_job(job: _Job, events: Any = None, progress: ProgressCallback | None = None) -> _JobResult:
    """Train the ensemble of one job and evaluate every member on its validation folds."""
    start = time.perf_counter()
    step = job.architecture.step_minutes
    samples = ft.training_samples(job.grid, step)
    rows = [rows_inside(samples, m) for m in job.train_masks]

    def report(event: EpochReport) -> None:
        if events is not None:
            events.put(event)
        if progress is not None:
            progress(event)

    fit = train_ensemble(
        job.architecture,
        samples.features,
        samples.target_k,
        rows,
        config=job.config,
        progress=report,
        label=job.label,
    )
    runs, one, counts = [], [], []
    for model, mask in zip(fit.icnns, job.validation_masks, strict=True):
        mse, count = multi_step_metric(
            model, job.grid, HORIZONS_MIN[job.metric], mask, max_starts=job.max_eval_starts
        )
        runs.append(mse)
        counts.append(count)
        one.append(one_step_metric(model, samples, rows_inside(samples, mask))[0])
    return _JobResult(
        network=job.network,
        metric=job.metric,
        runs=tuple(runs),
        one_step=tuple(one),
        n_train=tuple(int(r.size) for r in rows),
        n_rollouts=tuple(counts),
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
    """Outcome of the study: per network and metric one MSE (K^2) per repeat."""

    settings: CvSettings
    folds: dict[str, Any]
    splits: tuple[tuple[int, ...], ...]
    runs: dict[str, dict[str, tuple[float | None, ...]]]
    one_step: dict[str, dict[str, tuple[float | None, ...]]]
    n_train: dict[str, dict[str, tuple[int, ...]]]
    n_rollouts: dict[str, dict[str, tuple[int, ...]]]
    durations_s: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        """The ``cv.json`` document of the design notes, with folds, splits and durations."""
        s = self.settings
        labels = self.folds["labels"]
        return {
            "networks": {
                name: {metric: stats(v) for metric, v in metrics.items()}
                for name, metrics in self.runs.items()
            },
            "one_step": {
                name: {f"{METRIC_STEP_MINUTES[m]}min": stats(v) for m, v in metrics.items()}
                for name, metrics in self.one_step.items()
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
                    "steps": HORIZONS_MIN[metric] // step,
                    "max_starts": s.max_eval_starts,
                }
                for metric, step in METRIC_STEP_MINUTES.items()
            },
            "training": {
                "epochs": {f"{step}min": s.epochs(step) for step in METRIC_STEP_MINUTES.values()},
                "hidden": {
                    f"{step}min": list(icnn.TABLE_1[step][0])
                    for step in METRIC_STEP_MINUTES.values()
                },
                "beta_k": {
                    f"{step}min": icnn.TABLE_1[step][1] for step in METRIC_STEP_MINUTES.values()
                },
                "lr": s.lr,
                "batch_size": s.batch_size,
                "epochs_scale": s.epochs_scale,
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
    # longest first, so that parallel workers finish together
    for metric in ("6h", "1h"):
        step = METRIC_STEP_MINUTES[metric]
        for k, name in enumerate(settings.networks):
            arch, variant = NETWORK_PARTS[name]
            architecture = icnn.Architecture.paper(
                arch, variant, step, epochs=settings.epochs(step)
            )
            seed = settings.seed * 1000 + 10 * k + (1 if metric == "6h" else 0)
            config = TrainingConfig(lr=settings.lr, batch_size=settings.batch_size, seed=seed)
            jobs.append(
                _Job(
                    name,
                    metric,
                    architecture,
                    config,
                    grid,
                    train_masks,
                    validation_masks,
                    settings.max_eval_starts,
                )
            )
    jobs.sort(key=lambda j: (j.metric != "6h", j.architecture.arch != "picnn"))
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
    durations: dict[str, float] = {}
    for r in results:
        runs[r.network][r.metric] = r.runs
        one[r.network][r.metric] = r.one_step
        n_train[r.network][r.metric] = r.n_train
        n_roll[r.network][r.metric] = r.n_rollouts
        durations[f"{r.network} {METRIC_STEP_MINUTES[r.metric]}min"] = r.seconds
    order = ("1h", "6h")
    for name in s.networks:
        runs[name] = {m: runs[name][m] for m in order if m in runs[name]}
        one[name] = {m: one[name][m] for m in order if m in one[name]}
        n_train[name] = {m: n_train[name][m] for m in order if m in n_train[name]}
        n_roll[name] = {m: n_roll[name][m] for m in order if m in n_roll[name]}
    durations["total"] = time.perf_counter() - start
    return CvResult(
        settings=s,
        folds=folds.describe(grid),
        splits=splits,
        runs=runs,
        one_step=one,
        n_train=n_train,
        n_rollouts=n_roll,
        durations_s=durations,
    )
