"""``icnn-mpc cv``: the paper's cross-validation study (Figure 5), with the leak forms and the
linear baseline next to the paper's four networks.

Writes ``DIR/cv.json`` (MSE in K^2 per network for 1-hour, 6-hour and 24-hour predictions:
median, IQR, min, max and every run; see ``models.icnn.crossval`` for which model predicts
which horizon) and ``DIR/cv.png`` (box plots, one panel per horizon, log scale).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import torch

from models.icnn import crossval, dataset
from models.icnn.fit_loop import EpochReport
from service.cli import CommandError

LABELS = {
    "picnn-mpc": "PICNN$_{MPC}$",
    "picnn-amos": "PICNN$_{Amos}$",
    "ficnn-mpc": "FICNN$_{MPC}$",
    "ficnn-amos": "FICNN$_{Amos}$",
    "picnn-leak": "leak",
    "picnn-stable": "stable",
    "picnn-mass": "mass",
    "armax": "ARX",
}


def _networks(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in crossval.NETWORKS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown network(s) {unknown}; choose from {', '.join(crossval.NETWORKS)}"
        )
    return names


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "cv",
        help="cross-validate the networks and the linear baseline (paper Figure 5)",
        description=(
            "Cut the data into 12 one-month folds, train on 9 random folds and validate on the "
            "other 3, repeatedly, for FICNN and PICNN in the 'mpc' and 'amos' variants (a "
            "20-minute model for 1-hour and 24-hour, a 180-minute model for 6-hour "
            "predictions), and for the leak forms and the linear baseline (one 20-minute "
            "model for every horizon)."
        ),
    )
    parser.add_argument(
        "--networks",
        type=_networks,
        default=crossval.NETWORKS,
        help=f"comma-separated subset of {','.join(crossval.NETWORKS)} (default: all)",
    )
    parser.add_argument(
        "--rollout-steps",
        type=int,
        default=None,
        help="K of the leak forms' rollout loss (default: 6 for 20 minutes)",
    )
    parser.add_argument("--data", required=True, type=Path, help="measurement table (CSV)")
    parser.add_argument(
        "--repeats",
        type=int,
        default=10,
        help="random splits per network (paper: 100; default: %(default)s)",
    )
    parser.add_argument("--out", required=True, type=Path, help="directory for cv.json, cv.png")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    parser.add_argument(
        "--epochs-scale",
        type=float,
        default=1.0,
        help="multiply the Table 1 epochs, e.g. 0.25 for a quick look (default: %(default)s)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="processes training side by side (default: %(default)s)",
    )
    parser.add_argument("--lr", type=float, default=3e-3, help="Adam step (default: %(default)s)")
    parser.add_argument(
        "--batch-size", type=int, default=64, help="mini-batch size (default: %(default)s)"
    )
    parser.add_argument(
        "--max-eval-starts",
        type=int,
        default=None,
        help="cap the validation rollouts per model (default: all)",
    )
    parser.add_argument(
        "--max-gap-minutes",
        type=float,
        default=60.0,
        help="longest temperature gap interpolated (default: %(default)s)",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    try:
        settings = crossval.CvSettings(
            repeats=args.repeats,
            seed=args.seed,
            epochs_scale=args.epochs_scale,
            lr=args.lr,
            batch_size=args.batch_size,
            workers=args.workers,
            max_eval_starts=args.max_eval_starts,
            networks=args.networks,
            rollout_steps=args.rollout_steps,
        )
    except ValueError as exc:
        raise CommandError(str(exc)) from exc
    torch.set_num_threads(1)
    data = dataset.load_base_grid(args.data, max_gap_minutes=args.max_gap_minutes)
    folds = crossval.make_folds(data.grid, settings.n_folds)
    if folds.kind == "equal-length":
        print(
            f"cv: the data span fewer than {settings.n_folds} calendar months; using "
            f"{settings.n_folds} folds of equal length",
            file=sys.stderr,
        )
    else:
        print(f"cv: folds are the months {folds.labels[0]} .. {folds.labels[-1]}", file=sys.stderr)

    def progress(report: EpochReport) -> None:
        if report.epoch == report.epochs or report.epoch % 5 == 0 or report.epoch == 1:
            print(
                f"cv: {report.label} ({len(report.loss_k2)} repeats) epoch "
                f"{report.epoch}/{report.epochs}, median loss "
                f"{float(sorted(report.loss_k2)[len(report.loss_k2) // 2]):.4g} K^2 "
                f"({report.elapsed_s:.0f} s)",
                file=sys.stderr,
                flush=True,
            )

    result = crossval.cross_validate(data.grid, settings, progress)
    doc = result.to_json()
    doc["data"] = data.summary.to_dict()
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.out / "cv.json"
    json_path.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    png_path = args.out / "cv.png"
    plot(doc, png_path)
    medians = {
        name: {metric: v["median"] for metric, v in metrics.items()}
        for name, metrics in doc["networks"].items()
    }
    print(
        json.dumps(
            {
                "cv_json": str(json_path),
                "cv_png": str(png_path),
                "median_mse_k2": medians,
                "folds": doc["folds"]["kind"],
                "seconds": round(doc["durations_s"]["total"], 1),
            },
            indent=1,
        )
    )
    return 0


def plot(doc: dict[str, Any], path: Path) -> None:
    """Box plots of the runs like the paper's Figure 5 (whiskers at min and max), one panel per
    horizon, log scale (the paper's networks and the leak forms differ by orders of magnitude)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = [
        ("1h", "1 hour prediction"),
        ("6h", "6 hour prediction"),
        ("24h", "24 hour prediction, 20-minute model"),
    ]
    fig = Figure(figsize=(4.2 * len(panels), 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels))
    for ax, (metric, title) in zip(axes, panels, strict=True):
        names = [n for n in doc["networks"] if metric in doc["networks"][n]]
        data = [
            [r for r in doc["networks"][n][metric]["runs"] if r is not None and r > 0]
            for n in names
        ]
        keep = [i for i, d in enumerate(data) if d]
        if keep:
            ax.boxplot(
                [data[i] for i in keep],
                whis=(0, 100),
                tick_labels=[LABELS.get(names[i], names[i]) for i in keep],
            )
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_ylabel("MSE [K$^2$]")
        ax.tick_params(axis="x", labelrotation=45)
        ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=120, format="png")
