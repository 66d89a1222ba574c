"""``icnn-mpc bench-solver``: every MPC solver on the same realistic problems."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from models.control.comfort import ComfortBand
from models.control.horizon import build_horizon, capacity_from_data, parse_steps
from models.control.mpc import MPCSettings
from models.control.solvers import EXACT_SOLVERS, SOLVERS
from models.icnn.rollout import Horizon
from service.cli import CommandError


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "bench-solver",
        help="benchmark the MPC solvers (speed, optimality gap, violation)",
        description=(
            "Build N MPC problems from states of a measurement table and solve each with every "
            "solver in one process. Times include building the problem from the state."
        ),
    )
    p.add_argument(
        "--model",
        action="append",
        required=True,
        metavar="MODEL.json",
        help="model artifact; give a 20-minute and a 180-minute model for the paper's horizon",
    )
    p.add_argument("--data", required=True, help="measurement table (CSV) to draw states from")
    p.add_argument("--cases", type=int, default=200, help="number of problems (default 200)")
    p.add_argument("--out", default="bench.json", help="result JSON; a plot goes beside it")
    p.add_argument(
        "--solvers",
        default=",".join(sorted(SOLVERS)),
        help=f"comma-separated subset of {sorted(SOLVERS)}; all but cobyla need 'mpc' networks",
    )
    p.add_argument(
        "--steps",
        default=None,
        help="steps per model, e.g. '20:3,180:2' (default: 3 x 20 min + 2 x 180 min)",
    )
    p.add_argument("--mode", choices=["cooling", "heating"], default="cooling")
    p.add_argument(
        "--max-heat-kwh",
        type=float,
        default=None,
        help="panel capacity per 20-minute period, kWh (default: the largest delivered in the "
        "data in the mode's direction, so that the models are not asked to extrapolate)",
    )
    p.add_argument("--time-limit", type=float, default=10.0, help="seconds per solve")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=run)


def _horizon(model_paths: list[str], steps_arg: str | None) -> Horizon:
    from models.icnn.artifact import load

    models = {}
    for path in model_paths:
        loaded = load(path)
        models[loaded.icnn.step_minutes] = loaded.icnn
    return build_horizon(models, None if steps_arg is None else parse_steps(steps_arg))


def run(args: argparse.Namespace) -> int:
    from models.control.solver_benchmark import run_cases, select_cases, summarise, times_ms
    from models.icnn.dataset import load_base_grid

    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    unknown = [s for s in solvers if s not in SOLVERS]
    if unknown or not solvers:
        raise CommandError(f"--solvers: unknown {unknown}; choose from {sorted(SOLVERS)}")
    if args.cases < 1:
        raise CommandError(f"--cases must be at least 1, got {args.cases}")
    horizon = _horizon(args.model, args.steps)
    exact = sorted(set(solvers) & EXACT_SOLVERS)
    other = sorted(
        {f"{s.model.arch}-{s.model.variant}" for s in horizon.steps if not s.model.rollout_convex}
    )
    if exact and other:
        raise CommandError(
            f"--solvers {','.join(exact)}: the exact solvers need 'mpc' networks (convex along "
            f"rollouts), the models are {','.join(other)}; use --solvers cobyla"
        )
    grid = load_base_grid(args.data).grid
    comfort = ComfortBand()
    max_heat = args.max_heat_kwh
    if max_heat is None:
        max_heat = capacity_from_data(grid.heat_energy_kwh, args.mode)
    settings = MPCSettings(mode=args.mode, time_limit_s=args.time_limit, max_heat_kwh=max_heat)
    cases = select_cases(grid, horizon, comfort, settings, args.cases, args.seed)
    print(
        f"bench-solver: {len(cases)} cases ({sum(c.binding for c in cases)} where the band binds "
        f"without heat), solvers {solvers}",
        file=sys.stderr,
    )

    def progress(done: int, total: int) -> None:
        if done == total or done % max(1, total // 20) == 0:
            print(f"bench-solver: {done}/{total} cases", file=sys.stderr, flush=True)

    results = run_cases(grid, horizon, comfort, settings, cases, solvers, progress)
    document = summarise(cases, results)
    document["horizon"] = [
        {"step_minutes": s.model.step_minutes, "arch": s.model.arch, "variant": s.model.variant}
        for s in horizon.steps
    ]
    document["mode"] = args.mode
    document["max_heat_kwh"] = max_heat
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    _plot(times_ms(results), out.with_suffix(".png"))
    print(json.dumps(document["solvers"], indent=2))
    print(f"bench-solver: wrote {out} and {out.with_suffix('.png')}", file=sys.stderr)
    return 0


def _plot(times: Mapping[str, NDArray[np.float64]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    names = list(times)
    ax.boxplot([times[n] for n in names], tick_labels=names, whis=(5, 95))
    ax.set_yscale("log")
    ax.set_ylabel("solve time incl. problem build [ms]")
    ax.set_title("MPC solvers on the same problems")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
