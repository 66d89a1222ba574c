"""Shared steps of the model benchmarks: train forms on cv splits, score them, check stability."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from models.icnn import crossval, forms, multistep, stability, training
from models.icnn.features import BaseGrid
from models.icnn.model import StepModel

#: states per model for the spectral radius, and for the perturbed 72-hour rollouts
RADIUS_STATES = 100
PERTURBED_STATES = 20
PERTURBATION_K = 5.0
PERTURBATION_HOURS = 72


def splits(grid: BaseGrid, repeats: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(train masks, validation masks) of ``repeats`` cv splits: 3 of 12 months validate."""
    folds = crossval.make_folds(grid)
    rng = np.random.default_rng(seed)
    train, val = [], []
    for _ in range(repeats):
        chosen = sorted(int(k) for k in rng.choice(12, 3, replace=False))
        val.append(folds.mask(chosen))
        train.append(folds.mask([k for k in range(12) if k not in chosen]))
    return train, val


def stability_of(
    model: StepModel, grid: BaseGrid, mask: np.ndarray, rng: np.random.Generator
) -> dict[str, Any]:
    """Spectral radius at RADIUS_STATES measured states of ``mask`` and the halving time of a
    PERTURBATION_K perturbation over PERTURBATION_HOURS from PERTURBED_STATES states."""
    one = multistep.rollout_samples(grid, model.step_minutes, model.schema, 1)
    rows = multistep.samples_inside(one, mask)
    pick = rng.choice(rows, size=min(RADIUS_STATES, rows.size), replace=False)
    radii = stability.spectral_radii(model, one, np.sort(pick))
    steps = PERTURBATION_HOURS * 60 // model.step_minutes
    long = multistep.rollout_samples(grid, model.step_minutes, model.schema, steps)
    rows = multistep.samples_inside(long, mask)
    pick = rng.choice(rows, size=min(PERTURBED_STATES, rows.size), replace=False)
    response = stability.perturbation_response(model, long, np.sort(pick), PERTURBATION_K)
    halving = response.halving_h
    final = np.abs(response.gap_k[:, -1])
    return {
        "spectral_radius_max": float(radii.max()),
        "spectral_radius_median": float(np.median(radii)),
        "states": int(radii.size),
        "halving_h_max": None if not np.all(np.isfinite(halving)) else float(halving.max()),
        "halved_within_72h": bool(np.all(np.isfinite(halving))),
        "gap_after_72h_k_max": float(final.max()) if np.all(np.isfinite(final)) else None,
        "stable_by_construction": bool(model.stable_by_construction),
    }


def score(
    name: str,
    grid: BaseGrid,
    train_masks: Sequence[np.ndarray],
    val_masks: Sequence[np.ndarray],
    seed: int,
    *,
    max_starts: int | None = None,
    with_stability: bool = True,
) -> dict[str, Any]:
    """Train ``name`` on every split (members side by side) and score it as ``cv`` does.

    Returns {"runs": {metric: [MSE per split]}, "stability": {"20min": [...], ...},
    "seconds": {...}}.
    """
    table = crossval.metrics_of(name)
    steps = sorted({st for _, st in table.values()})
    runs: dict[str, list[float | None]] = {m: [] for m in table}
    checks: dict[str, list[dict[str, Any]]] = {}
    seconds: dict[str, float] = {}
    rng = np.random.default_rng(seed)
    for step in steps:
        fit = forms.fit_members(
            name, grid, step, list(train_masks), forms.FitSettings(seed=seed + step)
        )
        seconds[f"{step}min"] = round(fit.seconds, 1)
        for model, mask in zip(fit.models, val_masks, strict=True):
            for metric, (minutes, st) in table.items():
                if st == step:
                    mse, _ = training.multi_step_metric(
                        model, grid, minutes, mask, max_starts=max_starts
                    )
                    runs[metric].append(mse if mse is None or math.isfinite(mse) else None)
            if with_stability:
                checks.setdefault(f"{step}min", []).append(stability_of(model, grid, mask, rng))
    return {"runs": runs, "stability": checks, "seconds": seconds}


def median(values: Sequence[float | None]) -> float | None:
    finite = [v for v in values if v is not None]
    return float(np.median(finite)) if finite else None


def summary(values: Sequence[float | None]) -> dict[str, Any]:
    """median and IQR of the finite values (None when there are none)."""
    finite = np.array([v for v in values if v is not None], dtype=np.float64)
    if finite.size == 0:
        return {"median": None, "iqr": None, "n": 0}
    q25, q50, q75 = np.percentile(finite, [25, 50, 75])
    return {"median": float(q50), "iqr": float(q75 - q25), "n": int(finite.size)}
