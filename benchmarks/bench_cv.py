"""Benchmark: the cross-validation study with 10 repeats on a year of data.

Target: under 10 minutes on 2 CPU cores. Prints the figures and writes them as JSON (default
``out/bench_cv.json``; the study's cv.json and cv.png go to ``out/bench_cv/``). Without ``--data``
a year of synthetic RC-room data is generated (``synthetic.py``).

    .venv/bin/python benchmarks/bench_cv.py [--data YEAR.csv] [--repeats 10] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from service import cli

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_training import year_csv

TARGET_S = 600.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="measurement table (CSV)")
    parser.add_argument("--out", type=Path, default=Path("out/bench_cv.json"))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    args = parser.parse_args()
    study_dir = args.out.with_suffix("")
    with tempfile.TemporaryDirectory() as tmp:
        path = year_csv(args.data, Path(tmp))
        t0 = time.perf_counter()
        status = cli.main(["cv", "--data", str(path), "--repeats", str(args.repeats),
                           "--out", str(study_dir), "--workers", str(args.workers)])  # fmt: skip
        seconds = time.perf_counter() - t0
    if status:
        return status
    doc = json.loads((study_dir / "cv.json").read_text())
    figures = {
        "repeats": args.repeats,
        "workers": args.workers,
        "seconds": round(seconds, 1),
        "target_seconds": TARGET_S,
        "ratio_to_target": round(seconds / TARGET_S, 3),
        "folds": doc["folds"]["kind"],
        "median_mse_k2": {
            name: {m: v["median"] for m, v in metrics.items()}
            for name, metrics in doc["networks"].items()
        },
        "durations_s": doc["durations_s"],
        "data": str(args.data) if args.data else "synthetic year (benchmarks/synthetic.py)",
        "cpu_count": os.cpu_count(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=1) + "\n", encoding="utf-8")
    print(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
