"""Benchmark: a site's first weeks from an empty store, on rooms nobody tuned the controller on.

Rooms of ``models.room.population`` (a seed the solver and closed-loop work did not use; the
draw is stratified over ``--population-size`` rooms, so a room is its seed, that size and its
name, whatever ``--rooms`` picks), each in two climates (Basel's typical year and the
synthetic generator), in the season its panels serve (auto rooms: heating from 4 January;
rooms that only cool: from 1 June). Per room and climate two backtests of ``--days`` days,
from a store that holds nothing:

- ``commissioned``: ``serve``'s controller of a room without a model, with the service's
  defaults (commissioning, excitation, training jobs of ``icnn-mpc commission`` in their own
  processes, gate, shadow, weekly retraining), and ``max_heat_kwh`` left at its default: the
  capacity comes from the site's own data; ``--forms`` (default ``armax``) is what it trains;
- ``thermostat``: the same controller with commissioning off (the band-following thermostat);
- with ``--baselines``: ``thermostat-fixed`` (the gateway's thermostat on one setpoint all day)
  and ``oracle`` (the MPC's problem planned on the true room); with ``--without-floor`` the
  commissioned controller again with its safety floor off.

A season of evidence: ``--season cooling --start 2021-05-01 --days 150`` (or ``heating``,
``2021-11-01``, ``--days 150``), ``--after-days`` as long, ``--baselines
thermostat-fixed,oracle --without-floor``; the models are the site's own first weeks.

Reports per room: the day the MPC took over, the form the gate chose and its validation
figures, the comfort (K h) and energy of the ``--after-days`` after the MPC took over against
the thermostat's over the same days, and the commissioning weeks' comfort against the
thermostat's (what the excitation cost). Targets (docs/commissioning.md): MPC within 14 days in
every room; after it, comfort at most the thermostat's + 0.1 K h per week; over a season, the
energy targets too (at or below the thermostat's, 15 % below the fixed setpoint's, within 5 %
of the oracle's), and the share of the cycles the floor, the watchdog or a fallback decided.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_commissioning.py \\
        [--population-seed 11] [--population-size 24] [--rooms 8] [--only room00,room03] \\
        [--climates basel,synthetic] \\
        [--days 42] [--after-days 28] [--season heating --start 2021-11-01] \\
        [--baselines thermostat-fixed,oracle] [--without-floor] [--steps 20:21] \\
        [--workers 2] [--out out/commissioning.json] [--work out/commissioning]
    .venv/bin/python benchmarks/bench_commissioning.py --judge out/commissioning.json \\
        --out out/rejudged.json

Writes JSON and a plot beside it (comfort, the day the MPC took over, and with baselines the
energy of each controller against the band-following thermostat's); progress goes to stderr.
``--judge`` runs nothing: it judges and plots an earlier run's results again.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WEATHER_DIR = REPO.parent / "shared" / "data" / "weather"
CLIMATES = {"basel": WEATHER_DIR / "basel_typical_year_1h.csv", "synthetic": None}
START = {"heating": "2021-01-04", "cooling": "2021-06-01"}
MPC_KINDS = ("mpc", "floor")


def say(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def _window_figures(run: Any, start_s: int, end_s: int, band: Any) -> dict[str, float]:
    from service.backtest.kpi import MINUTE_H

    m = run.minutes
    pick = (m.time_s > start_s) & (m.time_s <= end_s)
    lower, upper = band.bounds(m.time_s[pick].astype(np.float64))
    room = m.room_c[pick]
    excess = np.maximum(0.0, room - upper) + np.maximum(0.0, lower - room)
    heat = m.heat_kwh[pick]
    return {"violation_kh": round(float(excess.sum() * MINUTE_H), 4),
            "energy_kwh": round(float(np.abs(heat).sum()), 3),
            "days": round((end_s - start_s) / 86400, 2)}


def _cycle_shares(run: Any, start_s: int, end_s: int) -> dict[str, float]:
    """The share of the cycles in (start_s, end_s] that each kind decided (mpc, floor,
    comfort_watchdog, the fallbacks)."""
    picked = [c.kind for c in run.cycles if start_s < c.time_s <= end_s]
    return {k: round(picked.count(k) / len(picked), 4) for k in sorted(set(picked))}


def _live_capacity_kwh(folder: Path, season: str) -> float | None:
    """The capacity the commissioned room's live version measured in ``season``, kWh per
    20 minutes (None: no live version)."""
    from service.registry import Registry
    from service.store import Store

    store = Store(folder / "commissioned.sqlite")
    live = (store.lifecycle("room") or {}).get("live")
    store.close()
    for v in Registry(folder / "models").versions("room"):
        if v.name == live:
            value = (v.report.get("capacity_kwh") or {}).get(season)
            return None if value is None else float(value)
    return None


def run_room(job: dict[str, Any]) -> dict[str, Any]:
    """The backtests of one room and climate (the commissioned controller, the thermostat,
    and the baselines asked for); the commissioned one's store and versions stay in the
    room's work folder."""
    from models.room.plant import RoomParameters
    from models.timebase import format_utc, parse_utc
    from service.backtest.loop import BacktestSpec, run_backtest
    from service.config import RoomSettings
    from service.registry import Registry
    from service.simroom.device import WeatherSource
    from service.store import Store

    folder = Path(job["folder"])
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    params = RoomParameters(**job["params"])
    season = job["season"] or ("cooling" if params.mode == "cooling" else "heating")
    start_s = parse_utc(job["start"] or START[season])
    weather = WeatherSource(job["weather"], job["seed"])
    wall = time.perf_counter()
    runs = {}
    kinds = ["commissioned", "thermostat", *job["baselines"]]
    if job["without_floor"]:
        kinds.insert(1, "commissioned-no-floor")
    for kind in kinds:
        commissioning = kind.startswith("commissioned")
        fields: dict[str, Any] = {}
        if kind == "commissioned-no-floor":
            fields["safety_floor"] = False
        if job["shortfall_memory_h"] is not None:
            fields["shortfall_memory_h"] = job["shortfall_memory_h"]
        if kind == "oracle":  # plans with the capacity the site's own data gave the MPC
            fields["max_heat_kwh"] = _live_capacity_kwh(folder, season) or 0.25
        room = RoomSettings(name="room", steps=job["steps"],
                            commissioning={"enabled": commissioning, "forms": job["forms"]},
                            **fields)
        spec = BacktestSpec(controller="commissioned" if commissioning else kind,
                            start_s=start_s, days=job["days"], room=room, params=params,
                            warmup_days=0.1, seed=job["seed"],
                            registry=folder / ("models" if kind == "commissioned"
                                               else f"models-{kind}"))
        runs[kind] = run_backtest(spec, weather, store_path=folder / f"{kind}.sqlite")
        say(f"{job['name']} {job['climate']} {season}: {kind} done "
            f"({time.perf_counter() - wall:.0f} s)")
    band = RoomSettings(name="room").comfort_band("Europe/Zurich")
    commissioned = runs["commissioned"]
    took_over = next((c.time_s for c in commissioned.cycles if c.kind in MPC_KINDS), None)
    end_s = start_s + round(job["days"] * 86400)
    out: dict[str, Any] = {"room": job["name"], "climate": job["climate"], "season": season,
                           "start": format_utc(start_s), "days": job["days"],
                           "wall_s": round(time.perf_counter() - wall, 1)}
    out["mpc_day"] = None if took_over is None else round((took_over - start_s) / 86400, 2)
    counted: dict[str, int] = {}
    for c in commissioned.cycles:
        counted[c.kind] = counted.get(c.kind, 0) + 1
    out["cycles"] = counted
    before_end = took_over if took_over is not None else end_s
    out["commissioning"] = {
        "commissioned": _window_figures(commissioned, start_s, before_end, band),
        "thermostat": _window_figures(runs["thermostat"], start_s, before_end, band)}
    if took_over is not None:
        after_end = min(end_s, took_over + round(job["after_days"] * 86400))
        out["after"] = {kind: _window_figures(run, took_over, after_end, band)
                        for kind, run in runs.items()}
        out["after_cycles"] = {kind: _cycle_shares(run, took_over, after_end)
                               for kind, run in runs.items() if kind.startswith("commissioned")}
    store = Store(folder / "commissioned.sqlite")
    doc = store.lifecycle("room") or {}
    out["lifecycle"] = {k: doc.get(k) for k in ("phase", "live", "previous", "reason")}
    out["pulse"] = (store.state_doc("room", "pulse") or {}).get("chosen")
    out["events"] = [f"{format_utc(e.time_s)} {e.event}: {e.reason}"[:300]
                     for e in reversed(store.audit("room", 100))]
    store.close()
    versions = Registry(folder / "models").versions("room")
    out["versions"] = [{"version": v.name, "form": v.form, "accepted": v.accepted,
                        "gate": [{s["horizon_h"]: s["candidate_rmse_k"] for s in g["scores"]}
                                 for g in v.report.get("gate", [])],
                        "capacity_kwh": v.report.get("capacity_kwh")} for v in versions]
    first_live = next((e for e in out["events"] if " lifecycle mpc: " in e), None)
    out["first_live"] = first_live
    return out


def judge(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The targets, room by room."""

    def named(picked: list[dict[str, Any]]) -> list[str]:
        return [f"{r['room']}-{r['climate']}" for r in picked]

    def hits(test: Any) -> list[str] | str:
        """The room-climates whose figures after the MPC took over pass ``test``."""
        try:
            return named([r for r in results if r.get("after") and test(r["after"])])
        except KeyError as missing:
            return f"not run ({missing})"

    def comfort_within(kind: str) -> Any:
        """``kind``'s comfort at most the band-following thermostat's + 0.1 K h a week."""
        return lambda a: (a[kind]["violation_kh"] <= a["thermostat"]["violation_kh"]
                          + 0.1 * a["commissioned"]["days"] / 7.0)

    out: dict[str, Any] = {
        "room_climates": len(results),
        "mpc_within_14_days": named([r for r in results
                                     if r["mpc_day"] is not None and r["mpc_day"] <= 14]),
        "mpc_within_7_days": named([r for r in results
                                    if r["mpc_day"] is not None and r["mpc_day"] <= 7]),
        "comfort_at_or_below_thermostat_plus_0.1_kh_per_week": hits(
            comfort_within("commissioned")),
        "all": named(results)}
    # the season's energy targets (docs/decisions.md): against both thermostats and the oracle
    out["energy_at_or_below_thermostat"] = hits(
        lambda a: a["commissioned"]["energy_kwh"] <= a["thermostat"]["energy_kwh"])
    out["energy_15pct_below_fixed_setpoint"] = hits(
        lambda a: a["commissioned"]["energy_kwh"] <= 0.85 * a["thermostat-fixed"]["energy_kwh"])
    out["energy_within_5pct_of_oracle"] = hits(
        lambda a: a["commissioned"]["energy_kwh"] <= 1.05 * a["oracle"]["energy_kwh"])
    # whether the fixed setpoint's target is within reach at all: the oracle's own saving
    out["oracle_15pct_below_fixed_setpoint"] = hits(
        lambda a: a["oracle"]["energy_kwh"] <= 0.85 * a["thermostat-fixed"]["energy_kwh"])
    # the band-following thermostat's comfort target, without the floor (its share)
    out["comfort_without_floor_at_or_below_thermostat_plus_0.1_kh_per_week"] = hits(
        comfort_within("commissioned-no-floor"))
    return out


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['room']}\n{r['climate']}" for r in results]
    x = np.arange(len(results))
    others = [k for k in ("commissioned", "commissioned-no-floor", "thermostat-fixed", "oracle")
              if any(k in (r.get("after") or {}) for r in results)]
    fig, axes = plt.subplots(3 if len(others) > 1 else 2, 1,
                             figsize=(max(8, len(results) * 0.8), 10 if len(others) > 1 else 7))
    ax1, ax2 = axes[0], axes[1]
    if len(others) > 1:  # energy against the band-following thermostat's, per controller
        ax3 = axes[2]
        width = 0.8 / len(others)
        for i, kind in enumerate(others):
            ratio = [100.0 * (a[kind]["energy_kwh"] / a["thermostat"]["energy_kwh"] - 1.0)
                     if a and kind in a and a["thermostat"]["energy_kwh"] > 0 else 0.0
                     for a in (r.get("after") for r in results)]
            ax3.bar(x - 0.4 + width * (i + 0.5), ratio, width, label=kind)
        ax3.axhline(0.0, color="black", linewidth=0.8)
        ax3.set_ylabel("energy against the\nband-following thermostat, %")
        ax3.set_xticks(x, labels, fontsize=7)
        ax3.legend(fontsize=7)
    after = [r.get("after") for r in results]
    ax1.bar(x - 0.2, [a["thermostat"]["violation_kh"] if a else 0 for a in after], 0.4,
            label="thermostat")
    ax1.bar(x + 0.2, [a["commissioned"]["violation_kh"] if a else 0 for a in after], 0.4,
            label="commissioned MPC")
    ax1.set_ylabel("K h after the MPC took over")
    ax1.set_yscale("symlog", linthresh=1.0)
    ax1.legend()
    ax2.bar(x, [r["mpc_day"] if r["mpc_day"] is not None else 0 for r in results])
    ax2.axhline(14, color="red", linestyle="--", label="target: 14 days")
    ax2.set_ylabel("day the MPC took over")
    ax2.legend()
    for ax in (ax1, ax2):
        ax.set_xticks(x, labels, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    from models.room.population import draw_rooms

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--population-seed", type=int, default=11)
    parser.add_argument("--population-size", type=int, default=24,
                        help="how many rooms are drawn (a room is its seed, this size and its "
                        "name: the draw is stratified over the whole population)")
    parser.add_argument("--rooms", type=int, default=8,
                        help="the first this many drawn rooms outside Payerne")
    parser.add_argument("--only", default=None, metavar="ROOM[,ROOM]",
                        help="of those rooms, run only these (e.g. room00,room03)")
    parser.add_argument("--climates", default="basel,synthetic")
    parser.add_argument("--days", type=float, default=42.0)
    parser.add_argument("--after-days", type=float, default=28.0)
    parser.add_argument("--workers", type=int, choices=(1, 2), default=2)
    parser.add_argument("--forms", default="armax",
                        help="what commissioning trains (the service's default adds picnn-mass "
                        "from 14 days; its training takes minutes per job, so the benchmark "
                        "leaves it out unless asked)")
    parser.add_argument("--steps", default=None, metavar="20:N",
                        help="the rooms' MPC horizon (the setting `steps`; default: the "
                        "service's, 21 steps of 20 minutes for one model)")
    parser.add_argument("--season", choices=("cooling", "heating"), default=None,
                        help="run every room in this season (rooms whose panels serve the "
                        "other only are left out); default: the season each room's panels "
                        "serve, heating for rooms that serve both")
    parser.add_argument("--start", default=None, metavar="YYYY-MM-DD",
                        help=f"first day (default: {START['heating']} in heating, "
                        f"{START['cooling']} in cooling)")
    parser.add_argument("--baselines", default="",
                        help="more baselines over the same days, of thermostat-fixed (one "
                        "setpoint all day) and oracle (the MPC's problem on the true room, "
                        "with the capacity the commissioned room measured)")
    parser.add_argument("--without-floor", action="store_true",
                        help="also the commissioned controller with the safety floor off, so "
                        "that the floor's share shows")
    parser.add_argument("--shortfall-memory", type=float, default=None, metavar="H",
                        help="the rooms' shortfall_memory_h (default: the service's, 48; 0: "
                        "the safety floor without its memory of panels that fell short)")
    parser.add_argument("--out", type=Path, default=REPO / "out" / "commissioning.json")
    parser.add_argument("--judge", type=Path, default=None, metavar="JSON",
                        help="run nothing: judge and plot the results of an earlier run again "
                        "(written to --out)")
    parser.add_argument("--work", type=Path, default=REPO / "out" / "commissioning")
    args = parser.parse_args()
    if args.judge is not None:
        doc = json.loads(args.judge.read_text())
        doc["judgement"] = judge(doc["results"])
        _write(doc, args.out)
        return 0
    climates = [c.strip() for c in args.climates.split(",") if c.strip()]
    unknown = sorted(set(climates) - set(CLIMATES))
    if unknown:
        parser.error(f"--climates: unknown {unknown}; known: {sorted(CLIMATES)}")
    population = [r for r in draw_rooms(args.population_size, seed=args.population_seed)
                  if r.climate != "payerne"][:args.rooms]
    if len(population) < args.rooms:
        parser.error(f"--rooms {args.rooms}: a population of {args.population_size} has "
                     f"{len(population)} rooms outside Payerne; raise --population-size")
    if args.only is not None:
        wanted = set(args.only.split(","))
        population = [r for r in population if r.name in wanted]
    if args.season is not None:
        population = [r for r in population if r.params.mode in ("auto", args.season)]
    baselines = [b.strip() for b in args.baselines.split(",") if b.strip()]
    unknown = sorted(set(baselines) - {"thermostat-fixed", "oracle"})
    if unknown:
        parser.error(f"--baselines: unknown {unknown}; known: thermostat-fixed, oracle")
    jobs = []
    for room in population:
        for climate in climates:
            weather = CLIMATES[climate]
            jobs.append({"name": room.name, "climate": climate, "params": room.params.to_dict(),
                         "weather": None if weather is None else str(weather),
                         "seed": room.seed, "days": args.days, "after_days": args.after_days,
                         "forms": [f.strip() for f in args.forms.split(",") if f.strip()],
                         "steps": args.steps, "season": args.season, "start": args.start,
                         "baselines": baselines, "without_floor": args.without_floor,
                         "shortfall_memory_h": args.shortfall_memory,
                         "folder": str(args.work / f"{room.name}-{climate}")})
    say(f"{len(jobs)} room-climates of population seed {args.population_seed}, "
        f"{args.workers} at a time, {args.days:g} days each")
    started = time.perf_counter()
    results = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for result in pool.map(run_room, jobs):
            a = result.get("after")
            say(f"{result['room']} {result['climate']} {result['season']}: MPC from day "
                f"{result['mpc_day']}, live {result['lifecycle'].get('live')}, pulses "
                f"{(result['pulse'] or {}).get('period_s', 'not chosen')}; after: " +
                ("-" if a is None else
                 f"{a['commissioned']['violation_kh']:.2f} K h / "
                 f"{a['commissioned']['energy_kwh']:.1f} kWh against the thermostat's "
                 f"{a['thermostat']['violation_kh']:.2f} K h / "
                 f"{a['thermostat']['energy_kwh']:.1f} kWh") +
                f" ({result['wall_s']:.0f} s)")
            results.append(result)
    doc = {"population_seed": args.population_seed, "population_size": args.population_size,
           "days": args.days, "steps": args.steps,
           "season": args.season, "start": args.start, "baselines": baselines,
           "after_days": args.after_days, "climates": climates,
           "wall_s": round(time.perf_counter() - started, 1), "results": results,
           "judgement": judge(results)}
    _write(doc, args.out)
    return 0


def _write(doc: dict[str, Any], out: Path) -> None:
    """The run's JSON at ``out``, its plot beside it, and the judgement on stdout."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    plot(doc["results"], out.with_suffix(".png"))
    say(f"wrote {out} and {out.with_suffix('.png')}")
    print(json.dumps(doc["judgement"], indent=2))


if __name__ == "__main__":
    sys.exit(main())
