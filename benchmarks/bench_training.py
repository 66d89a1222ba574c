"""Benchmark: train one 20-minute PICNN ("mpc") on a year of data, Table 1 settings.

Target: under 60 s on 2 CPU cores for ~26,000 samples and 20 epochs. Prints the figures and
writes them as JSON (default ``out/bench_training.json``).

    .venv/bin/python benchmarks/bench_training.py [--data YEAR.csv] [--threads 1]

Without ``--data`` a year of synthetic RC-room data is generated (see ``synthetic.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from models.icnn import dataset, training
from models.icnn import features as ft

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synthetic import synthetic_year, write_csv

TARGET_S = 60.0


def year_csv(data: Path | None, workdir: Path) -> Path:
    if data is not None:
        return data
    print("bench: generating a synthetic year of 5-minute data", file=sys.stderr)
    return write_csv(synthetic_year(), workdir / "synthetic-year.csv")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="measurement table (CSV)")
    parser.add_argument("--out", type=Path, default=Path("out/bench_training.json"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--arch", default="picnn", choices=("picnn", "ficnn"))
    parser.add_argument("--variant", default="mpc", choices=("mpc", "amos"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        path = year_csv(args.data, Path(tmp))
        t0 = time.perf_counter()
        data = dataset.load_base_grid(path)
        load_s = time.perf_counter() - t0
    samples = ft.training_samples(data.grid, 20)
    result = training.fit(
        samples, args.arch, args.variant, 20,
        progress=lambda r: print(f"bench: epoch {r.epoch}/{r.epochs} loss {r.loss_k2[0]:.4g} K^2 "
                                 f"({r.elapsed_s:.1f} s)", file=sys.stderr),
    )  # fmt: skip
    figures = {
        "network": f"{args.arch}-{args.variant}",
        "step_minutes": 20,
        "samples": int(samples.target_k.size),
        "epochs": result.architecture.epochs,
        "batch_size": 64,
        "train_seconds": round(result.seconds, 2),
        "target_seconds": TARGET_S,
        "ratio_to_target": round(result.seconds / TARGET_S, 3),
        "load_seconds": round(load_s, 2),
        "train_one_step_mse_k2": result.metrics["train_one_step"],
        "data": str(args.data) if args.data else "synthetic year (benchmarks/synthetic.py)",
        "torch_threads": args.threads,
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=1) + "\n", encoding="utf-8")
    print(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
