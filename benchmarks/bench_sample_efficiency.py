"""Benchmark: accuracy against the amount of training data, best convex network vs linear ARX.

For each room (``rooms.population``, the project's room first) and each of ``--repeats`` cv
splits (3 of 12 months validate), the models are trained on 1 week, 1 month, 3 months or 9 months
(all training months) and scored as ``cv`` scores them (MSE at the end of 1, 6 and 24 hours,
20-minute model alone). Reports per room and data size each form's median and IQR and which is
better by how much; writes JSON (default ``out/bench_sample_efficiency.json``) and a plot.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_sample_efficiency.py [--rooms 4]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch
from form_study import score, summary
from rooms import RoomCase, population, simulate_room

from models.icnn import crossval
from models.icnn.features import BaseGrid

SIZES_DAYS = (7, 30, 91, 273)
DAY = 72  # base periods


def _init() -> None:
    torch.set_num_threads(1)


def size_masks(
    grid: BaseGrid, repeats: int, seed: int
) -> tuple[dict[int, list[np.ndarray]], list[np.ndarray]]:
    """Training masks per data size (one per split) and the validation masks."""
    folds = crossval.make_folds(grid)
    rng = np.random.default_rng(seed)
    train: dict[int, list[np.ndarray]] = {d: [] for d in SIZES_DAYS}
    val = []
    for _ in range(repeats):
        chosen = sorted(int(k) for k in rng.choice(12, 3, replace=False))
        val.append(folds.mask(chosen))
        months = [k for k in range(12) if k not in chosen]
        train[273].append(folds.mask(months))
        train[91].append(folds.mask(rng.choice(months, 3, replace=False).tolist()))
        month = int(rng.choice(months))
        train[30].append(folds.mask([month]))
        idx = np.flatnonzero(folds.fold_of == month)
        first = int(rng.integers(idx[0], max(idx[0] + 1, idx[-1] - 7 * DAY)))
        week = np.zeros(len(grid), dtype=bool)
        week[first : first + 7 * DAY] = True
        train[7].append(week & folds.mask([month]))
    return train, val


def run_room(case: RoomCase, names: list[str], repeats: int) -> dict[str, Any]:
    start = time.perf_counter()
    grid = simulate_room(case)
    train, val = size_masks(grid, repeats, case.seed)
    sizes: dict[str, Any] = {}
    for days in SIZES_DAYS:
        entry: dict[str, Any] = {}
        for name in names:
            result = score(name, grid, train[days], val, case.seed, with_stability=False)
            entry[name] = {m: summary(v) for m, v in result["runs"].items()}
            entry[name]["seconds"] = result["seconds"]
        entry["comparison"] = compare(entry, names)
        sizes[f"{days}d"] = entry
        print(f"bench: {case.name} {days} d {json.dumps(entry['comparison'])}", file=sys.stderr)
    return {"room": case.describe(), "sizes": sizes, "seconds": round(time.perf_counter() - start)}


def compare(entry: dict[str, Any], names: list[str]) -> dict[str, Any]:
    if len(names) != 2:
        return {}
    a, b = names
    out = {}
    for metric in ("1h", "6h", "24h"):
        ma, mb = entry[a][metric]["median"], entry[b][metric]["median"]
        if ma and mb:
            out[metric] = {
                "better": a if ma < mb else b,
                "ratio_worse_over_better": max(ma, mb) / min(ma, mb),
            }
    return out


def plot(doc: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15.0, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    for ax, metric in zip(axes, ("1h", "6h", "24h"), strict=True):
        for room in doc["rooms"]:
            for name, style in zip(doc["forms"], ("-o", "--s"), strict=False):
                ys = [room["sizes"][f"{d}d"][name][metric]["median"] for d in SIZES_DAYS]
                ax.plot(
                    SIZES_DAYS,
                    [y if y else float("nan") for y in ys],
                    style,
                    label=f"{room['room']['name'].split()[0]} {name}",
                )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(SIZES_DAYS, ["1 week", "1 month", "3 months", "9 months"])
        ax.set_title(f"{metric} prediction")
        ax.set_ylabel("median MSE [K$^2$]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6)
    fig.savefig(path, dpi=120, format="png")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rooms", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--forms", default="picnn-mass,armax")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--out", type=Path, default=Path("out/bench_sample_efficiency.json"))
    args = parser.parse_args()
    names = [n.strip() for n in args.forms.split(",") if n.strip()]
    cases = population(args.rooms)
    start = time.perf_counter()
    with ProcessPoolExecutor(
        args.workers, mp_context=get_context("spawn"), initializer=_init
    ) as pool:
        rooms = [f.result() for f in [pool.submit(run_room, c, names, args.repeats) for c in cases]]
    doc = {
        "forms": names,
        "sizes_days": list(SIZES_DAYS),
        "repeats": args.repeats,
        "rooms": rooms,
        "seconds": round(time.perf_counter() - start, 1),
        "unit": "K^2",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    plot(doc, args.out.with_suffix(".png"))
    print(
        json.dumps(
            {
                r["room"]["name"]: {d: r["sizes"][d]["comparison"] for d in r["sizes"]}
                for r in rooms
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
