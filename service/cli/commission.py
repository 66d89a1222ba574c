"""``icnn-mpc commission``: train a room's candidates from its store and judge them by the gate.

Runs in a process of its own (``serve`` starts it on schedule; an operator may run it by hand):
reads the room's readings from the store up to ``--until``, keeps the last ``--holdout-days``
out, fits every form the data allow (``armax`` with numpy and Clarabel alone; ``picnn-mass``
only where torch is installed and the data span ``--network-min-days``), judges each with
:mod:`models.icnn.gate` against persistence and the room's current version, and stores every
candidate, accepted or not, with its report in the registry (:mod:`service.registry`). With
``--candidate`` it judges the given artifacts instead of training. Prints one JSON document
(``chosen``: the accepted candidate with the least 6-hour error, or None) and exits 0; 2 for a
command that cannot run (no store, no data).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import tempfile
from pathlib import Path
from typing import Any, cast

import numpy as np

from models.control.horizon import capacity_from_data
from models.errors import ArtifactError, ConfigError
from models.icnn import armax, artifact, gate
from models.icnn.features import BaseGrid
from models.icnn.model import StepModel
from models.timebase import BASE_PERIOD_S, SECONDS_PER_DAY, format_utc, parse_utc
from service.cli import CommandError

#: the forms commissioning trains, in the order tried
FORMS = ("armax", "picnn-mass")
#: the least span of data before the networks are trained, d (the linear form needs less)
NETWORK_MIN_DAYS = 14.0


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "commission", help="train a room's candidate models from its store and gate them",
        description="Fit the candidates a room's stored data allow, judge each on the held-out "
        "last days against persistence and the current version, and store them all in the "
        "registry with their reports.")
    parser.add_argument("--store", required=True, type=Path, help="the controller's SQLite file")
    parser.add_argument("--room", required=True)
    parser.add_argument("--registry", required=True, type=Path, help="the versions' folder")
    parser.add_argument("--until", default=None, metavar="ISO8601",
                        help="use readings up to this instant (default: all)")
    parser.add_argument("--holdout-days", type=float, default=gate.GateSettings().holdout_days)
    parser.add_argument("--min-days", type=float, default=7.0,
                        help="refuse to train on a shorter span of data")
    parser.add_argument("--forms", default=",".join(FORMS),
                        help=f"comma-separated, of {', '.join(FORMS)}")
    parser.add_argument("--network-min-days", type=float, default=NETWORK_MIN_DAYS)
    parser.add_argument("--current", default=None, metavar="VERSION",
                        help="the room's live version, the rival every candidate must beat")
    parser.add_argument("--candidate", action="append", type=Path, default=[],
                        help="judge this artifact instead of training (repeat for several)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from service.registry import Registry
    from service.store import Store, StoreError

    if not args.store.is_file():
        raise CommandError(f"--store {args.store}: no such file")
    until = 2**62 if args.until is None else parse_utc(args.until)
    try:
        store = Store(args.store)
        rows = store.readings(args.room, 0, until)
        store.close()
    except StoreError as exc:
        raise CommandError(str(exc)) from None
    grid = _grid(rows, args.room)
    days = _complete_days(grid)
    registry = Registry(args.registry)
    settings = gate.GateSettings(holdout_days=args.holdout_days)
    out: dict[str, Any] = {"room": args.room, "data": _data_summary(grid, days),
                           "capacity_kwh": _capacity(grid), "candidates": [], "chosen": None,
                           "notes": []}
    if not args.candidate and days < args.min_days - BASE_PERIOD_S / SECONDS_PER_DAY:
        out["notes"].append(f"{days:.1f} days of complete data, fewer than the {args.min_days:g} "
                            f"training needs")
        print(json.dumps(out))
        return 0
    current = _current_models(registry, args.room, args.current)
    holdout = settings.holdout_mask(grid)
    if args.candidate:
        candidates = {"imported": [_load(p) for p in args.candidate]}
    else:
        candidates = _train(args, grid, ~holdout, days, out["notes"])
    for form, step_models in candidates.items():
        reports = [gate.judge(m, grid, settings, current.get(m.step_minutes))
                   for m in step_models]
        accepted = bool(reports) and all(r.accepted for r in reports)
        reason = "; ".join(f"{r.step_minutes} min {r.reason}" for r in reports)
        with tempfile.TemporaryDirectory() as tmp:
            files = {}
            for m in step_models:
                name = f"model-{m.step_minutes}min.json"
                metadata = artifact.ModelMetadata(training={
                    "form": form, "data": out["data"], "holdout_days": settings.holdout_days})
                files[name] = artifact.save(Path(tmp) / name, cast(artifact.Model, m), metadata)
            version = registry.write(args.room, form, _created_s(grid), files, {
                "accepted": accepted, "reason": reason, "data": out["data"],
                "capacity_kwh": out["capacity_kwh"],
                "current": args.current, "gate": [r.to_dict() for r in reports],
                "settings": {"holdout_days": settings.holdout_days,
                             "persistence_margin": settings.persistence_margin,
                             "current_margin": settings.current_margin}})
        out["candidates"].append({"version": version.name, "form": form, "accepted": accepted,
                                  "reason": reason, "rmse_6h_k": _six_hour(reports)})
    accepted_ones = [c for c in out["candidates"] if c["accepted"]]
    if accepted_ones:
        out["chosen"] = min(accepted_ones, key=lambda c: c["rmse_6h_k"] or math.inf)["version"]
    print(json.dumps(out))
    return 0


def _grid(rows: list[Any], room: str) -> BaseGrid:
    from service.commissioning import grid_of

    grid = grid_of(rows, f"store of room {room}")
    if grid is None:
        raise CommandError(f"room {room}: {len(rows)} stored readings do not make a grid to "
                           "train on")
    return grid


def _capacity(grid: BaseGrid) -> dict[str, float]:
    """The most heat of one 20-minute period in each direction the data hold, kWh."""
    out = {}
    for mode in ("cooling", "heating"):
        try:
            out[mode] = round(capacity_from_data(grid.heat_energy_kwh, mode), 6)
        except ConfigError:
            continue
    return out


def _complete_days(grid: BaseGrid) -> float:
    complete = (np.isfinite(grid.room_temperature_c) & np.isfinite(grid.heat_energy_kwh)
                & np.isfinite(grid.ambient_temperature_c))
    return float(complete.sum()) * BASE_PERIOD_S / SECONDS_PER_DAY


def _data_summary(grid: BaseGrid, days: float) -> dict[str, Any]:
    end = grid.start_s + (len(grid) - 1) * BASE_PERIOD_S
    return {"from": format_utc(grid.start_s), "to": format_utc(end),
            "complete_days": round(days, 2)}


def _created_s(grid: BaseGrid) -> int:
    return grid.start_s + (len(grid) - 1) * BASE_PERIOD_S


def _current_models(registry: Any, room: str, version: str | None) -> dict[int, StepModel]:
    if version is None:
        return {}
    found = registry.get(room, version)
    return {m.step_minutes: m for m in (_load(p) for p in found.paths)}


def _load(path: Path) -> StepModel:
    try:
        return artifact.load(path).icnn
    except (ArtifactError, OSError, ValueError) as exc:
        raise CommandError(f"{path}: {exc}".splitlines()[0]) from None


def _train(args: argparse.Namespace, grid: BaseGrid, train_mask: np.ndarray, days: float,
           notes: list[str]) -> dict[str, list[StepModel]]:
    forms = [f.strip() for f in args.forms.split(",") if f.strip()]
    unknown = sorted(set(forms) - set(FORMS))
    if unknown:
        raise CommandError(f"--forms: unknown {unknown}; known: {', '.join(FORMS)}")
    out: dict[str, list[StepModel]] = {}
    for form in forms:
        if form == "armax":
            try:
                model, _ = armax.fit_on_grid(grid, 20, train_mask)
            except ValueError as exc:
                notes.append(f"armax: not fitted: {exc}")
                continue
            out[form] = [model]
        elif days < args.network_min_days:
            notes.append(f"{form}: not trained: {days:.1f} days of data, fewer than the "
                         f"{args.network_min_days:g} it needs")
        elif not _torch_installed():
            notes.append(f"{form}: not trained: torch is not installed here (the trainer "
                         "service or the training extra has it)")
        else:
            out[form] = _train_network(form, grid, train_mask)
    return out


def _torch_installed() -> bool:
    try:
        return importlib.util.find_spec("torch") is not None
    except (ImportError, ValueError):
        return False


def _train_network(form: str, grid: BaseGrid, train_mask: np.ndarray) -> list[StepModel]:
    from models.icnn import forms

    return [forms.train_model(form, grid, minutes, train_mask).model for minutes in (20, 180)]


def _six_hour(reports: list[gate.GateReport]) -> float | None:
    figures = [s.candidate_rmse_k for r in reports for s in r.scores if s.horizon_h == 6]
    return min(figures) if figures else None
