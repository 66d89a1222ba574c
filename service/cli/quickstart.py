"""The README's main job until the live demo exists: data, models and a solver benchmark.

Runs, each step through the ``icnn-mpc`` command line itself:

1. ``simulate-data``: a year of the simulated UMAR bedroom under its thermostat with exploratory
   valve excitation (synthetic weather by default; ``--weather`` for a file), 20-minute rows;
2. ``train``: the paper's PICNN ("mpc" variant) at 20 and at 180 minutes;
3. ``bench-solver``: the exact solver against COBYLA on states drawn from the data.

Everything lands in ``--out`` (default ``out/quickstart``); a summary JSON is printed at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from service.cli import main as cli


def _step(title: str, argv: list[str]) -> None:
    print(f"\n== {title}: icnn-mpc {' '.join(argv)}", file=sys.stderr, flush=True)
    begin = time.perf_counter()
    status = cli(argv)
    if status != 0:
        raise SystemExit(f"quickstart: '{title}' failed with status {status}")
    print(f"== {title}: done in {time.perf_counter() - begin:.1f} s", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.cli.quickstart", description=__doc__)
    parser.add_argument("--out", default="out/quickstart", type=Path)
    parser.add_argument("--weather", default=None, help="weather file (default: synthetic)")
    parser.add_argument("--days", type=int, default=365)
    parser.add_argument("--cases", type=int, default=40, help="solver benchmark problems")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    data = out / "data.csv"
    simulate = ["simulate-data", "--out", str(data), "--start", "2021-01-01"]
    simulate += ["--days", str(args.days), "--seed", str(args.seed), "--resolution-minutes", "20"]
    if args.weather:
        simulate += ["--weather", args.weather]
    _step("simulate a year of the room", simulate)
    models = {}
    for minutes in (20, 180):
        path = out / f"picnn-mpc-{minutes}min.json"
        _step(
            f"train the {minutes}-minute PICNN",
            [
                "train",
                "--data",
                str(data),
                "--arch",
                "picnn",
                "--variant",
                "mpc",
                "--step-minutes",
                str(minutes),
                "--out",
                str(path),
                "--seed",
                str(args.seed),
            ],
        )
        models[minutes] = path
    bench = out / "bench.json"
    _step(
        "benchmark the MPC solvers",
        [
            "bench-solver",
            "--model",
            str(models[20]),
            "--model",
            str(models[180]),
            "--data",
            str(data),
            "--cases",
            str(args.cases),
            "--out",
            str(bench),
        ],
    )
    summary = {
        "data": str(data),
        "models": {str(k): str(v) for k, v in models.items()},
        "metrics": {
            str(k): json.loads(v.read_text()).get("metrics")
            for k, v in models.items()
        },
        "bench": json.loads(bench.read_text())["solvers"],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
