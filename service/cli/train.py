"""``icnn-mpc train``: fit one model to a measurement table and write its JSON artifact.

The models are those of ``models.icnn.forms``: the paper's FICNN / PICNN ("mpc", "amos"), the
leak forms (PICNN "leak", "stable", "mass", trained on K-step rollouts) and the linear baseline
(``--arch armax``). The last ``--validation-fraction`` of the time range is held out: training
samples lie wholly before it, validation samples and rollouts wholly inside it. Progress (epoch,
loss) goes to stderr; a JSON summary of the run to stdout.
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
from models.icnn.leak import DEFAULT_SLOPE_CAP
from models.timebase import format_utc
from service.cli import CommandError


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
    torch.set_num_threads(max(1, args.threads))
    wall = time.perf_counter()
    data = dataset.load_base_grid(args.data, max_gap_minutes=args.max_gap_minutes)
    grid = data.grid
    train_mask, val_mask = training.time_split(len(grid), args.validation_fraction)
    print(f"train: {name}, {args.step_minutes} min, from {args.data}", file=sys.stderr)

    def progress(report: training.EpochReport) -> None:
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
            args.step_minutes,
            train_mask,
            settings,
            validation_mask=val_mask if args.validation_fraction > 0 else None,
            progress=progress,
        )
    except ValueError as exc:
        raise CommandError(f"{args.data}: {exc}") from exc
    samples = training.one_step_samples(grid, result.model)
    rows = training.rows_inside(samples, train_mask)
    start_index = samples.start_index[rows]
    time_s = grid.time_s
    arch = result.architecture
    summary_training = {
        "data": data.summary.to_dict(),
        "time_range": [
            format_utc(time_s[start_index.min()]), format_utc(time_s[start_index.max()])
        ],
        "samples": int(result.metrics["n_train"] or 0),
        "candidates": int(samples.n_candidates),
        "dropped": int(samples.n_dropped),
        "validation_fraction": args.validation_fraction,
        "validation_range": (
            [format_utc(time_s[np.flatnonzero(val_mask)[0]]), format_utc(time_s[-1])]
            if val_mask.any()
            else None
        ),
        "rollout_steps": result.rollout_steps,
        "epochs": None if arch is None else arch.epochs,
        "lr": args.lr,
        "batch_size": args.batch_size,
        "seed": args.seed,
        "seconds": round(result.seconds, 3),
        "loss_history_k2": result.loss_history_k2.tolist(),
    }
    path = artifact.save(
        args.out,
        result.model,
        artifact.ModelMetadata(training=summary_training, metrics=result.metrics),
    )
    out: dict[str, Any] = {
        "model": str(path),
        "network": name,
        "step_minutes": args.step_minutes,
        "hidden": None if arch is None else list(arch.hidden),
        "beta_k": None if arch is None else arch.beta_k,
        "epochs": None if arch is None else arch.epochs,
        "rollout_steps": result.rollout_steps,
        "samples": summary_training["samples"],
        "dropped": int(samples.n_dropped),
        "metrics_k2": result.metrics,
        "seconds": round(time.perf_counter() - wall, 3),
    }
    print(json.dumps(out, indent=1))
    return 0
