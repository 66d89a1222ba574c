"""How long a simulated year takes: ``python benchmarks/bench_simdata.py [--weather FILE]``.

Times weather preparation, the minute-by-minute simulation and writing the CSV separately and
prints one JSON object. The requirement it checks: a year at 1-minute resolution in under a minute.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from models.room.simdata import (
    SimulationConfig,
    simulate,
    weather_for_simulation,
    write_measurement_csv,
)
from models.timebase import parse_utc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--weather", type=Path, default=None, help="weather file (synthetic)")
    parser.add_argument("--start", default="2021-01-01")
    parser.add_argument("--days", type=float, default=365.0)
    parser.add_argument("--resolution-minutes", type=int, default=1, choices=(1, 20))
    args = parser.parse_args()
    config = SimulationConfig(
        start_s=parse_utc(args.start), days=args.days, resolution_minutes=args.resolution_minutes
    )
    t0 = time.perf_counter()
    weather, source = weather_for_simulation(args.weather, config.start_s, config.end_s, 0)
    t1 = time.perf_counter()
    table = simulate(weather, config)
    t2 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_measurement_csv(table, Path(tmp) / "bench.csv")
    t3 = time.perf_counter()
    minutes = config.minutes
    print(
        json.dumps(
            {
                "weather": source,
                "days": args.days,
                "resolution_minutes": args.resolution_minutes,
                "rows": len(table),
                "weather_s": round(t1 - t0, 2),
                "simulate_s": round(t2 - t1, 2),
                "write_csv_s": round(t3 - t2, 2),
                "total_s": round(t3 - t0, 2),
                "us_per_simulated_minute": round(1e6 * (t2 - t1) / minutes, 2),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
