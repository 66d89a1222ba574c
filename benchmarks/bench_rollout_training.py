"""Benchmark: train 20-minute models on K-step rollouts (K = 6) on a simulated year.

Target: under 60 s per model on these 2 cores (one torch thread), for the leak forms trained
through the shared rollout loop, with 20 epochs over the ~19,700 windows of 9 months. Also
reports the validation errors on the last 3 months. Writes JSON (default
``out/bench_rollout_training.json``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rollout_training.py [--data YEAR.csv]

Without ``--data`` the project's room is simulated for a year (``rooms.py``, room 0).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch
from rooms import population, simulate_room

from models.icnn import dataset, forms, training

TARGET_S = 60.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="measurement table (CSV)")
    parser.add_argument("--forms", default="picnn-leak,picnn-stable,picnn-mass")
    parser.add_argument("--rollout-steps", type=int, default=6)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("out/bench_rollout_training.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.data is not None:
        grid = dataset.load_base_grid(args.data).grid
    else:
        grid = simulate_room(population(1)[0])
    train, val = training.time_split(len(grid), 0.25)
    results = {}
    for name in [n.strip() for n in args.forms.split(",") if n.strip()]:
        begin = time.perf_counter()
        trained = forms.train_model(
            name,
            grid,
            20,
            train,
            forms.FitSettings(rollout_steps=args.rollout_steps),
            validation_mask=val,
            progress=lambda r: print(
                f"bench: {r.label} epoch {r.epoch}/{r.epochs} loss {r.loss_k2[0]:.4g} K^2 "
                f"({r.elapsed_s:.1f} s)",
                file=sys.stderr,
            ),
        )
        total = time.perf_counter() - begin
        results[name] = {
            "train_seconds": round(trained.seconds, 2),
            "seconds_with_validation": round(total, 2),
            "ratio_to_target": round(trained.seconds / TARGET_S, 3),
            "windows": trained.metrics["n_train"],
            "epochs": None if trained.architecture is None else trained.architecture.epochs,
            "rollout_steps": trained.rollout_steps,
            "validation_mse_k2": {m: trained.metrics.get(m) for m in ("1h", "6h", "24h")},
        }
        print(f"bench: {name} {json.dumps(results[name])}", file=sys.stderr)
    figures = {
        "target_seconds": TARGET_S,
        "batch_size": forms.ROLLOUT_BATCH_SIZE,
        "lr": forms.ROLLOUT_LR,
        "forms": results,
        "all_under_target": all(r["train_seconds"] < TARGET_S for r in results.values()),
        "data": str(args.data) if args.data else "project room, simulated year (rooms.py)",
        "torch_threads": args.threads,
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "machine": platform.processor() or platform.machine(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=1) + "\n", encoding="utf-8")
    print(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
