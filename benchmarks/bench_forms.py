"""Benchmark: the model forms on a population of rooms and climates, as ``cv`` scores them.

For every room of ``rooms.population`` a simulated year; for every form ``--repeats`` cv splits
(3 of 12 months validate) scored by the MSE of the room temperature at the end of 1, 6 and 24
hours (``models.icnn.crossval``; "24h_180" is the paper's 180-minute model over 8 steps), and on
every trained model the linearisation's spectral radius at 100 measured states and the halving
time of a 5 K perturbation over 72 hours. Targets, printed per room: the best form convex along
rollouts at least as good as picnn-amos at 6 h and 24 h; every stable form's free response
decaying. Writes JSON (default ``out/bench_forms.json``) and a plot beside it.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_forms.py [--rooms 8] [--repeats 2]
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

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch
from form_study import score, splits, summary
from rooms import RoomCase, population, simulate_room, solver_population

DEFAULT_FORMS = "picnn-amos,picnn-mpc,picnn-leak,picnn-stable,picnn-mass,armax"
CONVEX = ("picnn-mpc", "picnn-leak", "picnn-stable", "picnn-mass", "armax")


def _init() -> None:
    torch.set_num_threads(1)


def run_room(
    case: RoomCase, names: list[str], repeats: int, max_starts: int | None
) -> dict[str, Any]:
    start = time.perf_counter()
    grid = simulate_room(case)
    train, val = splits(grid, repeats, case.seed)
    out: dict[str, Any] = {"room": case.describe(), "forms": {}}
    for name in names:
        result = score(name, grid, train, val, case.seed, max_starts=max_starts)
        result["metrics"] = {m: summary(v) for m, v in result["runs"].items()}
        out["forms"][name] = result
        print(f"bench: {case.name} {name} {json.dumps(result['metrics'])}", file=sys.stderr)
    out["seconds"] = round(time.perf_counter() - start, 1)
    out["comparison"] = compare(out["forms"])
    return out


def _median(forms_doc: dict[str, Any], name: str, metric: str) -> float | None:
    m = forms_doc.get(name, {}).get("metrics", {}).get(metric)
    return None if m is None else m["median"]


def compare(forms_doc: dict[str, Any]) -> dict[str, Any]:
    """Per room: amos' reference, the best convex form at 6h and 24h, mass against armax."""
    amos = {
        "6h": _median(forms_doc, "picnn-amos", "6h"),
        "24h": min(
            (v for v in (_median(forms_doc, "picnn-amos", m) for m in ("24h", "24h_180")) if v),
            default=None,
        ),
    }
    out: dict[str, Any] = {"amos_k2": amos}
    for metric in ("1h", "6h", "24h"):
        candidates = {n: _median(forms_doc, n, metric) for n in CONVEX if n in forms_doc}
        finite = {n: v for n, v in candidates.items() if v is not None}
        if not finite:
            continue
        best = min(finite, key=lambda n: finite[n])
        reference = _median(forms_doc, "picnn-amos", metric) if metric == "1h" else amos[metric]
        out[f"best_convex_{metric}"] = {
            "form": best,
            "mse_k2": finite[best],
            "amos_mse_k2": reference,
            "amos_over_best": None if not reference else reference / finite[best],
            "matches_or_beats_amos": None if reference is None else finite[best] <= reference,
        }
    for metric in ("1h", "6h", "24h"):
        mass, arx = _median(forms_doc, "picnn-mass", metric), _median(forms_doc, "armax", metric)
        if mass and arx:
            out[f"mass_vs_armax_{metric}"] = {
                "better": "picnn-mass" if mass < arx else "armax",
                "armax_over_mass": arx / mass,
            }
    return out


def _plotted(metrics: dict[str, Any], metric: str) -> float | None:
    """The median of ``metric``; at 24 h the better of a paper network's two models (its
    20-minute one diverges by orders of magnitude)."""
    values = [metrics.get(m, {}).get("median") for m in (metric, f"{metric}_180")]
    finite = [v for v in values if v]
    return min(finite) if finite else None


def plot(doc: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rooms = doc["rooms"]
    names = doc["forms"]
    fig = Figure(figsize=(5.0 * 3, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    width = 0.8 / len(names)
    for ax, metric in zip(axes, ("1h", "6h", "24h"), strict=True):
        for k, name in enumerate(names):
            values = [_plotted(r["forms"][name]["metrics"], metric) for r in rooms]
            xs = [i + (k - len(names) / 2) * width for i in range(len(rooms))]
            ax.bar(xs, [v if v else float("nan") for v in values], width, label=name)
        ax.set_yscale("log")
        ax.set_xticks(range(len(rooms)), [r["room"]["name"].split()[0] for r in rooms])
        title = f"{metric}: median MSE over the splits"
        if metric == "24h":
            title += "\n(paper's networks: the better of 20 and 180 min)"
        ax.set_title(title)
        ax.set_ylabel("MSE [K$^2$]")
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.savefig(path, dpi=120, format="png")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rooms", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--forms", default=DEFAULT_FORMS)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--max-starts", type=int, default=None, help="validation rollouts cap")
    parser.add_argument(
        "--population",
        choices=("spread", "lhs"),
        default="spread",
        help="spread: rooms.population (UMAR-like spread, blinds); lhs: the rooms of "
        "models.room.population with a year of data (wider ranges)",
    )
    parser.add_argument("--out", type=Path, default=Path("out/bench_forms.json"))
    args = parser.parse_args()
    names = [n.strip() for n in args.forms.split(",") if n.strip()]
    cases = population(args.rooms) if args.population == "spread" else solver_population(args.rooms)
    start = time.perf_counter()
    with ProcessPoolExecutor(
        args.workers, mp_context=get_context("spawn"), initializer=_init
    ) as pool:
        futures = [pool.submit(run_room, c, names, args.repeats, args.max_starts) for c in cases]
        rooms = [f.result() for f in futures]
    doc = {
        "forms": names,
        "population": args.population,
        "repeats": args.repeats,
        "rooms": rooms,
        "seconds": round(time.perf_counter() - start, 1),
        "unit": "K^2",
    }
    for metric in ("6h", "24h"):
        flags = [r["comparison"].get(f"best_convex_{metric}", {}) for r in rooms]
        doc[f"best_convex_matches_or_beats_amos_{metric}"] = all(
            f.get("matches_or_beats_amos") for f in flags
        )
    doc["stable_forms_decay_everywhere"] = all(
        c["spectral_radius_max"] < 1.0 and c["halved_within_72h"]
        for r in rooms
        for n, f in r["forms"].items()
        for checks in f["stability"].values()
        for c in checks
        if c["stable_by_construction"]
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    plot(doc, args.out.with_suffix(".png"))
    brief = {
        r["room"]["name"]: {
            k: v for k, v in r["comparison"].items() if k.startswith(("best_convex", "mass_vs"))
        }
        for r in rooms
    }
    print(json.dumps(brief, indent=1))
    print(
        json.dumps(
            {k: v for k, v in doc.items() if k.startswith(("best_convex", "stable", "seconds"))},
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
