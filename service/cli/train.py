"""``icnn-mpc train``: fit one model to a measurement table and write its JSON artifact.

The models are those of ``models.icnn.forms``: the paper's FICNN / PICNN ("mpc", "amos"), the
leak forms (PICNN "leak", "stable", "mass", trained on K-step rollouts) and the linear baseline
(``--arch armax``). The last ``--validation-fraction`` of the time range is held out: training
samples lie wholly before it, validation samples and rollouts wholly inside it. Progress goes to
stderr, a JSON summary of the run to stdout.

Before any training, :func:`check_data` refuses fewer than ``MIN_TRAINING_SAMPLES`` complete
training samples, or a validation part without a complete sample or shorter than the longest
rollout it must score (history plus 6 hours; the 24-hour figure is None where it is shorter),
and warns (stderr and the summary's ``warnings``) below ``RECOMMENDED_DAYS`` days of data.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.icnn import artifact, dataset, forms, training
from models.icnn.features import BaseGrid, TrainingSamples
from models.icnn.fit_loop import EpochReport
from models.icnn.leak import DEFAULT_SLOPE_CAP
from models.timebase import BASE_PERIOD_S, SECONDS_PER_DAY, format_utc
from service.cli import CommandError

#: Fewest complete training samples accepted (72 = one day of 20-minute samples).
MIN_TRAINING_SAMPLES = 72
#: Below this span of data the run goes on with a warning, days.
RECOMMENDED_DAYS = 14.0
#: The longest validation horizon the validation part must hold, minutes (the 24-hour figure is
#: None where it is shorter).
REQUIRED_VALIDATION_MIN = 360


def _widths(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected widths like 9,9,9,9, got {text!r}") from None
    if not widths or any(w < 1 for w in widths):
        raise argparse.ArgumentTypeError(f"widths must be positive integers, got {text!r}")
    return widths


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "train",
        help="fit one model (ICNN or the linear baseline) to a measurement table",
        description=(
            "Fit an FICNN or PICNN ('mpc' variant: convex over multi-step rollouts; 'amos': "
            "convex for one step; PICNN 'leak', 'stable', 'mass': convex along rollouts with "
            "a leak term, 'stable' and 'mass' with a free response that decays by "
            "construction) with the paper's Table 1 defaults, or the physics-informed linear "
            "baseline (--arch armax); validate it on the last part of the data and write the "
            "model artifact (JSON)."
        ),
    )
    parser.add_argument("--data", required=True, type=Path, help="measurement table (CSV)")
    parser.add_argument("--arch", required=True, choices=("ficnn", "picnn", "armax"))
    parser.add_argument(
        "--variant",
        default=None,
        choices=("mpc", "amos", "leak", "stable", "mass", "physics"),
        help="required for ficnn and picnn; armax is 'physics'",
    )
    parser.add_argument(
        "--rollout-steps",
        type=int,
        default=None,
        help="K of the K-step rollout loss (default: 6 for 20-minute and 2 for 180-minute "
        "leak forms, 1 (one-step, the paper's) for mpc and amos)",
    )
    parser.add_argument(
        "--slope-cap",
        type=float,
        default=DEFAULT_SLOPE_CAP,
        help="stable, mass: cap on the network's temperature slope as a share of the leak "
        "(default: %(default)s)",
    )
    parser.add_argument("--step-minutes", required=True, type=int, choices=(20, 180))
    parser.add_argument("--out", required=True, type=Path, help="model artifact to write (JSON)")
    parser.add_argument(
        "--epochs",
        type=int,
        default=None,
        help="epochs (default: Table 1, 20 for 20 min, 40 for 180 min)",
    )
    parser.add_argument(
        "--hidden",
        type=_widths,
        default=None,
        help="hidden widths, e.g. 9,9,9,9 (default: Table 1)",
    )
    parser.add_argument(
        "--beta",
        type=float,
        default=None,
        help="output offset beta in K (default: Table 1, 0.8 or 12)",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    parser.add_argument(
        "--validation-fraction",
        type=float,
        default=0.25,
        help="last share of the time range held out (default: %(default)s)",
    )
    parser.add_argument(
        "--lr", type=float, default=None, help="Adam step (default: 3e-3, 1e-2 on rollouts)"
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="mini-batch size (default: 64, 256 on rollouts)",
    )
    parser.add_argument(
        "--max-gap-minutes",
        type=float,
        default=60.0,
        help="longest temperature gap interpolated (default: %(default)s)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads; 1 is fastest for these small networks (default: %(default)s)",
    )
    parser.set_defaults(handler=run)


def _form(args: argparse.Namespace) -> str:
    variant = args.variant if args.variant is not None else (
        "physics" if args.arch == "armax" else None
    )
    if variant is None:
        raise CommandError(f"--variant is required for --arch {args.arch}")
    try:
        return forms.form_name(args.arch, variant)
    except ValueError as exc:
        raise CommandError(f"--arch {args.arch} --variant {variant}: {exc}") from None


def run(args: argparse.Namespace) -> int:
    if not 0.0 <= args.validation_fraction < 1.0:
        raise CommandError(
            f"--validation-fraction must be in [0, 1), got {args.validation_fraction}"
        )
    if args.epochs is not None and args.epochs < 1:
        raise CommandError(f"--epochs must be >= 1, got {args.epochs}")
    name = _form(args)
    try:
        settings = forms.FitSettings(
            epochs=args.epochs,
            hidden=args.hidden,
            beta_k=args.beta,
            lr=args.lr,
            batch_size=args.batch_size,
            seed=args.seed,
            rollout_steps=args.rollout_steps,
            slope_cap=args.slope_cap,
        )
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    summary = train_artifact(
        args.data,
        args.out,
        name,
        args.step_minutes,
        settings,
        validation_fraction=args.validation_fraction,
        max_gap_minutes=args.max_gap_minutes,
        threads=args.threads,
    )
    print(json.dumps(summary, indent=1))
    return 0


def train_artifact(
    data: Path,
    out: Path,
    name: str,
    step_minutes: int,
    settings: forms.FitSettings,
    *,
    validation_fraction: float = 0.25,
    max_gap_minutes: float = 60.0,
    threads: int = 1,
) -> dict[str, Any]:
    """Fit form ``name`` (``models.icnn.forms``) of ``step_minutes`` to the table at ``data``,
    validate it on the last ``validation_fraction`` and write its artifact to ``out``.

    Uses ``threads`` torch threads (set for the process). Warnings and progress go to stderr;
    returns the summary that ``train`` prints. Raises CommandError for data that cannot train or
    validate the model (``check_data``) or that the fit refuses.
    """
    torch.set_num_threads(max(1, threads))
    wall = time.perf_counter()
    loaded = dataset.load_base_grid(data, max_gap_minutes=max_gap_minutes)
    grid = loaded.grid
    train_mask, val_mask = training.time_split(len(grid), validation_fraction)
    samples = training.samples_of(grid, step_minutes, forms.schema_of(name, step_minutes))
    rows = training.rows_inside(samples, train_mask)
    warnings = check_data(data, grid, samples, rows, val_mask, validation_fraction)
    for warning in warnings:
        print(f"train: warning: {warning}", file=sys.stderr)
    print(
        f"train: {name}, {rows.size} samples of {step_minutes} min from {data} "
        f"({samples.n_dropped} dropped for missing values)",
        file=sys.stderr,
    )

    def progress(report: EpochReport) -> None:
        print(
            f"train: epoch {report.epoch}/{report.epochs} loss {report.loss_k2[0]:.5g} K^2 "
            f"({report.elapsed_s:.1f} s)",
            file=sys.stderr,
            flush=True,
        )

    try:
        result = forms.train_model(
            name,
            grid,
            step_minutes,
            train_mask,
            settings,
            validation_mask=val_mask if validation_fraction > 0 else None,
            progress=progress,
        )
    except ValueError as exc:
        raise CommandError(f"{data}: {exc}") from exc
    start_index = samples.start_index[rows]
    time_s = grid.time_s
    arch = result.architecture
    summary_training = {
        "data": loaded.summary.to_dict(),
        "time_range": [
            format_utc(time_s[start_index.min()]), format_utc(time_s[start_index.max()])
        ],
        "samples": int(result.metrics["n_train"] or 0),
        "candidates": int(samples.n_candidates),
        "dropped": int(samples.n_dropped),
        "validation_fraction": validation_fraction,
        "validation_range": (
            [format_utc(time_s[np.flatnonzero(val_mask)[0]]), format_utc(time_s[-1])]
            if val_mask.any()
            else None
        ),
        "rollout_steps": result.rollout_steps,
        "epochs": None if arch is None else arch.epochs,
        "lr": settings.lr,
        "batch_size": settings.batch_size,
        "seed": settings.seed,
        "seconds": round(result.seconds, 3),
        "loss_history_k2": result.loss_history_k2.tolist(),
        "warnings": warnings,
    }
    path = artifact.save(
        out,
        result.model,
        artifact.ModelMetadata(training=summary_training, metrics=result.metrics),
    )
    return {
        "model": str(path),
        "network": name,
        "step_minutes": step_minutes,
        "hidden": None if arch is None else list(arch.hidden),
        "beta_k": None if arch is None else arch.beta_k,
        "epochs": None if arch is None else arch.epochs,
        "rollout_steps": result.rollout_steps,
        "samples": summary_training["samples"],
        "dropped": int(samples.n_dropped),
        "metrics_k2": result.metrics,
        "seconds": round(time.perf_counter() - wall, 3),
        "warnings": warnings,
    }


def check_data(
    source: Path,
    grid: BaseGrid,
    samples: TrainingSamples,
    rows: np.ndarray,
    validation_mask: np.ndarray,
    validation_fraction: float,
) -> list[str]:
    """Refuse data that cannot fill the features and a validation split; warn when it is short.

    Raises CommandError naming the file and what is missing; returns the warnings.
    """
    days = (len(grid) - 1) * BASE_PERIOD_S / SECONDS_PER_DAY
    span = f"{source} spans {days:.3g} days"
    minutes = samples.step_minutes
    if rows.size < MIN_TRAINING_SAMPLES:
        raise CommandError(
            f"{span}: {rows.size} complete {minutes}-minute training samples "
            f"({samples.n_dropped} of {samples.n_candidates} dropped for missing values), "
            f"need at least {MIN_TRAINING_SAMPLES}; give more data (at least "
            f"{RECOMMENDED_DAYS:g} days are recommended)"
        )
    if validation_fraction > 0:
        held_out = int(np.count_nonzero(validation_mask))
        before = training.sample_window(minutes)[0]
        if samples.history_periods is not None:
            before = samples.history_periods
        longest = max(
            m for m in training.HORIZONS_MIN.values()
            if m <= REQUIRED_VALIDATION_MIN and training.horizon_steps(minutes, m) is not None
        )  # fmt: skip
        need = before + longest * 60 // BASE_PERIOD_S + 1
        validation = training.rows_inside(samples, validation_mask)
        if validation.size == 0 or held_out < need:
            raise CommandError(
                f"{span}: the validation part (last {validation_fraction:g}) has "
                f"{held_out} grid points and {validation.size} complete samples; scoring a "
                f"{minutes}-minute model needs {need} points ({longest // 60} h rollouts with "
                "their history); give more data or --validation-fraction 0"
            )
    if days < RECOMMENDED_DAYS:
        return [
            f"{span}, fewer than the recommended {RECOMMENDED_DAYS:g}: the model will see "
            "little of the weather and operating range, and its validation errors little of "
            "what it must predict"
        ]
    return []
