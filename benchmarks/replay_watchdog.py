"""Replay the comfort watchdog on recorded backtests: would it have taken a room from the MPC?

    .venv/bin/python benchmarks/replay_watchdog.py out/experiment out/experiment-horizon \\
        [--budget 2.0] [--out out/replay_watchdog.json]

Every backtest folder under the given ones (``cycles.csv`` beside ``minutes.csv``) is replayed
through ``models.control.watchdog`` at every cycle, against the default comfort band in the run's
time zone; a run with the watchdog is the same until its first trip. Prints and writes as JSON
each run's largest charge and first trip.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

from models.control.comfort import ComfortBand
from models.control.watchdog import DEFAULT_BUDGET_KH, ComfortWatchdog, MpcCycle
from models.timebase import format_utc


def replay(run: Path, budget_kh: float) -> dict[str, Any]:
    """The largest charge over the run (up to its first trip) and the first trip's time."""
    spec = json.loads((run / "kpi.json").read_text()).get("spec", {}) \
        if (run / "kpi.json").is_file() else {}
    watchdog = ComfortWatchdog(ComfortBand(timezone=spec.get("timezone", "Europe/Zurich")),
                               budget_kh)
    with (run / "minutes.csv").open(encoding="utf-8") as handle:
        room_c = {int(r["time_s"]): float(r["room_c"]) for r in csv.DictReader(handle)}
    with (run / "cycles.csv").open(encoding="utf-8") as handle:
        cycles = list(csv.DictReader(handle))
    judged: list[MpcCycle] = []
    peak, first_trip = 0.0, None
    for row in cycles:
        t = int(row["time_s"])
        charge = watchdog.charge_kh(t, judged, room_c)
        peak = max(peak, charge)
        if watchdog.verdict(t, judged, room_c) is not None:
            first_trip = t
            break
        # a cycle the MPC decided with a plan (a status), in the supply its duty acted in
        if row["mode"] == "mpc" and row["supply"] in ("cooling", "heating") and row["status"]:
            judged.append(MpcCycle(t, float(row["duty"]), row["supply"]))  # type: ignore[arg-type]
    return {"cycles": len(cycles), "peak_charge_kh": round(peak, 3),
            "first_trip": None if first_trip is None else format_utc(first_trip)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--budget", type=float, default=DEFAULT_BUDGET_KH, help="K h per 24 h")
    parser.add_argument("--out", type=Path, default=Path("out/replay_watchdog.json"))
    args = parser.parse_args()
    results: dict[str, Any] = {}
    for folder in args.folders:
        for cycles in sorted(folder.rglob("cycles.csv")):
            run = cycles.parent
            if not (run / "minutes.csv").is_file():
                continue
            results[str(run)] = r = replay(run, args.budget)
            print(f"{run}: largest charge {r['peak_charge_kh']:.2f} K h"
                  + (f", trips at {r['first_trip']}" if r["first_trip"] else ""), file=sys.stderr)
    tripped = sorted(k for k, r in results.items() if r["first_trip"])
    untripped = [r["peak_charge_kh"] for r in results.values() if not r["first_trip"]]
    summary = {"budget_kh": args.budget, "runs": len(results), "runs_that_trip": tripped,
               "largest_charge_without_a_trip": max(untripped, default=None),
               "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "results"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
