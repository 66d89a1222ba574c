"""Benchmark: the default MPC solver on a population of rooms, against COBYLA and brute force.

20 rooms over the documented ranges and three climates (``models.room.population``), picnn-mpc
20/180 trained on each, 50 states per room (cooling and heating, binding and not): 1,000
problems. Claims checked (``models.control.solver_population``): never worse than COBYLA or the
brute force by more than 1e-6 relative + 1e-9 absolute; every "optimal" confirmed by the brute
force; a median speed-up over COBYLA of at least 50; times by case type, problem build included.
Every tenth case times the solver and COBYLA again back to back (``same_run``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_population.py \\
        [--rooms 20] [--states 50] [--out out/bench_population.json] [--work out/population]

Writes the figures (JSON, every case included) and a plot beside it; progress goes to stderr.
``--work`` keeps each room's data, models and reference answers (COBYLA, brute force), so a
second run re-checks a changed solver on the same problems.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from models.control.solver_population import run_room, summarise
from models.control.solvers import DEFAULT_SOLVER
from models.room.population import draw_rooms

WEATHER_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "weather"
TARGET_SPEEDUP = 50.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rooms", type=int, default=20)
    parser.add_argument("--states", type=int, default=50, help="problems per room")
    parser.add_argument("--seed", type=int, default=0, help="seed of the room draw")
    parser.add_argument("--out", type=Path, default=Path("out/bench_population.json"))
    parser.add_argument("--work", type=Path, default=Path("out/population"))
    parser.add_argument("--weather-dir", type=Path, default=WEATHER_DIR)
    parser.add_argument("--solver", default=DEFAULT_SOLVER)
    parser.add_argument("--brute-samples", type=int, default=20000)
    parser.add_argument(
        "--retime-every", type=int, default=10,
        help="time the solver and COBYLA again on every k-th case, back to back (0: never)",
    )  # fmt: skip
    args = parser.parse_args()
    if not args.weather_dir.is_dir():
        print(f"bench: the reference weather folder {args.weather_dir} is missing", file=sys.stderr)
        return 2
    started = time.perf_counter()
    rooms = []
    for room in draw_rooms(args.rooms, args.seed):

        def say(text: str) -> None:
            print(f"bench: {text} [{time.perf_counter() - started:.0f} s]", file=sys.stderr,
                  flush=True)  # fmt: skip

        result = run_room(
            room, args.weather_dir, args.work, args.states, solver=args.solver,
            brute_samples=args.brute_samples, retime_every=args.retime_every, progress=say,
        )  # fmt: skip
        rooms.append(result)
    figures = summarise(rooms)
    figures["solver"] = args.solver
    figures["target_median_speedup"] = TARGET_SPEEDUP
    figures["seconds"] = round(time.perf_counter() - started, 1)
    document = {"figures": figures, "rooms": rooms}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=1, allow_nan=False) + "\n")
    _plot(rooms, args.out.with_suffix(".png"))
    shown = {k: v for k, v in figures.items() if k not in ("worse_than_cobyla",)}
    print(json.dumps(shown, indent=2))
    print(f"bench: wrote {args.out} and {args.out.with_suffix('.png')}", file=sys.stderr)
    failed = figures["worse_than_brute_force"] or figures.get("worse_than_cobyla")
    return 1 if failed or figures["optimal_not_confirmed"] else 0


def _plot(rooms: list[dict[str, object]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [r for room in rooms for r in room["cases"]]  # type: ignore[attr-defined]
    kinds = ["trivial", "upper only", "lower bound"]
    fig, (ax_t, ax_g) = plt.subplots(1, 2, figsize=(10, 4))
    data = [[r["time_ms"] for r in records if r["case_type"] == k] for k in kinds]
    cobyla = [r["cobyla"]["time_ms"] for r in records if "cobyla" in r]
    labels = [f"{k}\n({len(d)})" for k, d in zip(kinds, data, strict=True)] + ["COBYLA\n(all)"]
    ax_t.boxplot([d if d else [np.nan] for d in data] + [cobyla], tick_labels=labels,
                 whis=(5, 95))  # fmt: skip
    ax_t.set_yscale("log")
    ax_t.set_ylabel("time incl. problem build [ms]")
    ax_t.set_title("default solver by case type, and COBYLA")
    ax_t.grid(True, axis="y", which="both", alpha=0.3)
    for ref, marker in (("cobyla", "o"), ("brute_force", "x")):
        gaps = [(r["cost"] - r[ref]["cost"]) / max(abs(r[ref]["cost"]), 1e-9)
                for r in records if ref in r]  # fmt: skip
        ax_g.plot(sorted(gaps), marker, ms=3, label=f"vs {ref}")
    for level in (1e-6, -1e-6):
        ax_g.axhline(level, color="k", lw=0.8, ls="--")
    ax_g.set_yscale("symlog", linthresh=1e-9)
    ax_g.set_xlabel("problems, sorted")
    ax_g.set_ylabel("(J_default - J_ref) / J_ref")
    ax_g.set_title("relative gap to each reference (dashed: 1e-6)")
    ax_g.legend()
    ax_g.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
