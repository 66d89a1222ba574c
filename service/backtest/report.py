"""The experiment's comparison: results.json, results.md, one figure per period and scenario, and
the targets checked against the measured figures.

Targets (per period and scenario; "energy" is the season's: cooling in the summer periods,
heating in the winter one):

- PICNN-MPC's comfort violation (K h) at or below the thermostat's;
- PICNN-MPC's energy at least 20 % below the thermostat's (``energy_vs_thermostat`` <= -0.2);
- PICNN-MPC's energy within 15 % of the oracle's at comparable comfort (at most 0.5 K h or 25 %
  more violation, whichever is more), against the oracle and against the oracle with the MPC's
  pulse-width period of 1200 s;
- no cycle of an MPC falls back for a solver reason;
- the solve time p95 per cycle (reported, no target).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from service.backtest.catalogue import (
    SCENARIOS,
    ExperimentConfig,
    Period,
    RunTask,
    is_mpc,
    paper_events,
)
from service.backtest.kpi import KPI_KEYS, read_minutes
from service.backtest.loop import EVENTS, NOISY_FORECAST

SAVING_TARGET = 0.20
ORACLE_TARGET = 0.15
#: comfort counts as comparable within this much more violation than the reference, K h
COMPARABLE_KH = 0.5
COMPARABLE_SHARE = 0.25


def comparable_comfort(violation_kh: float, reference_kh: float) -> bool:
    """At most 0.5 K h or 25 % more comfort violation than the reference, whichever is more."""
    return violation_kh <= reference_kh + max(COMPARABLE_KH, COMPARABLE_SHARE * reference_kh)


def _energy_key(season: str) -> str:
    return "cooling_energy_kwh" if season == "cooling" else "heating_energy_kwh"


def _row(task: RunTask, kpi: dict[str, Any]) -> dict[str, Any]:
    row = {"period": task.period, "scenario": task.scenario, "controller": task.controller}
    row.update({k: kpi[k] for k in KPI_KEYS})
    for key in ("upper_violation_kh", "lower_violation_kh", "solver_fallbacks", "fallbacks",
                "degraded_cycles", "cycles", "statuses"):
        row[key] = kpi[key]
    row["commanded_minutes_fraction"] = kpi["gateway"]["commanded_minutes_fraction"]
    row["connection_lost_minutes"] = kpi["gateway"]["connection_lost_minutes"]
    row["wall_s"] = kpi["wall_s"]
    row["path"] = task.out
    return row


def _targets(period: Period, scenario: str, rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    energy = _energy_key(period.season)
    out: dict[str, Any] = {"period": period.name, "scenario": scenario, "energy": energy}
    picnn, thermostat, oracle = (rows.get(k) for k in ("picnn-mpc", "thermostat", "oracle"))
    if picnn is not None and thermostat is not None:
        out["violation_vs_thermostat"] = {
            "picnn_kh": picnn["comfort_violation_kh"],
            "thermostat_kh": thermostat["comfort_violation_kh"],
            "met": picnn["comfort_violation_kh"] <= thermostat["comfort_violation_kh"]}
        base = thermostat[energy]
        change = None if base <= 0 else picnn[energy] / base - 1.0
        out["energy_vs_thermostat"] = {
            "value": None if change is None else round(change, 4), "target": -SAVING_TARGET,
            "met": change is not None and change <= -SAVING_TARGET}
    for key, ref in (("energy_vs_oracle", oracle), ("energy_vs_oracle_1200s",
                                                     rows.get("oracle-1200s"))):
        if picnn is None or ref is None:
            continue
        excess = None if ref[energy] <= 0 else picnn[energy] / ref[energy] - 1.0
        comparable = comparable_comfort(picnn["comfort_violation_kh"],
                                        ref["comfort_violation_kh"])
        out[key] = {
            "value": None if excess is None else round(excess, 4), "target": ORACLE_TARGET,
            "picnn_violation_kh": picnn["comfort_violation_kh"],
            "oracle_violation_kh": ref["comfort_violation_kh"],
            "comparable_comfort": comparable,
            "met": excess is not None and abs(excess) <= ORACLE_TARGET and comparable}
    mpc = [r for r in rows.values() if is_mpc(r["controller"])]
    out["solver_fallbacks"] = {"value": sum(r["solver_fallbacks"] for r in mpc),
                               "met": all(r["solver_fallbacks"] == 0 for r in mpc)}
    out["solve_p95_ms"] = {r["controller"]: r["solve_time_ms"]["p95"] for r in mpc}
    return out


def results_document(config: ExperimentConfig, periods: Sequence[Period],
                     capacity: dict[str, float], tasks: Sequence[RunTask],
                     kpis: Sequence[dict[str, Any]], wall_s: float) -> dict[str, Any]:
    rows = [_row(t, k) for t, k in zip(tasks, kpis, strict=True)]
    targets = []
    for period in periods:
        for scenario in config.scenarios:
            group = {r["controller"]: r for r in rows
                     if r["period"] == period.name and r["scenario"] == scenario}
            targets.append(_targets(period, scenario, group))
    return {
        "periods": {p.name: {**p.describe(), "max_heat_kwh": round(capacity[p.season], 5)}
                    for p in periods},
        "scenarios": {name: {"forecast": f, "events": list(EVENTS.enabled) if e else []}
                      for name, (f, e) in SCENARIOS.items() if name in config.scenarios},
        "noisy_forecast": {"temperature_std_k": NOISY_FORECAST.temperature_std_k,
                           "irradiance_rel_std": NOISY_FORECAST.irradiance_rel_std},
        "event_rates": {k: v for k, v in vars(paper_events()).items() if "per_day" in k
                        or k.endswith("duration_h") or k in ("dropout_probability",
                                                             "blinds_gain_factor",
                                                             "noise_temperature_k")},
        "event_seed": next((t.seed for t in tasks if SCENARIOS[t.scenario][1]), None),
        "training": {s: {"start": r.start, "days": r.days, "seed": r.seed,
                         "weather": "synthetic", "epochs": r.epochs or "Table 1"}
                     for s, r in config.training.items() if s in capacity},
        "seed": config.seed,
        "solver": config.solver,
        "planning_margin_k": config.planning_margin_k,
        "runs": rows,
        "targets": targets,
        "wall_s": round(wall_s, 1),
    }


def write_results(document: dict[str, Any], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n",
                                      encoding="utf-8")
    (out / "results.md").write_text(markdown(document), encoding="utf-8")


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:+.0f} %"


def _ms(s: dict[str, Any]) -> str:
    if s["p50"] is None:
        return "-"
    return f"{s['p50']:.0f} / {s['p95']:.0f} / {s['max']:.0f}"


def markdown(document: dict[str, Any]) -> str:
    """The comparison table as Markdown, one section per period, then the targets."""
    lines = ["# The paper's experiment: closed-loop comparison", ""]
    for name, period in document["periods"].items():
        energy = _energy_key(period["season"])
        lines += [f"## {name}: {period['start'][:10]} + {period['days']} days "
                  f"({period['season']}, mean ambient {period['mean_ambient_c']} C, "
                  f"{period['weather']}, capacity {period['max_heat_kwh']} kWh per 20 min)", "",
                  "| scenario | controller | violation [K h] | max [K] | cooling [kWh] | "
                  "heating [kWh] | vs thermostat | vs oracle | fallback | solver fallbacks | "
                  "solve p50 / p95 / max [ms] |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        rows = [r for r in document["runs"] if r["period"] == name]
        for r in rows:
            same = {x["controller"]: x for x in rows if x["scenario"] == r["scenario"]}
            thermo = same.get("thermostat", {}).get(energy)
            oracle = same.get("oracle", {}).get(energy)
            vs_t = None if not thermo else r[energy] / thermo - 1.0
            vs_o = None if not oracle else r[energy] / oracle - 1.0
            lines.append(
                f"| {r['scenario']} | {r['controller']} | {r['comfort_violation_kh']:.2f} | "
                f"{r['max_violation_k']:.2f} | {r['cooling_energy_kwh']:.2f} | "
                f"{r['heating_energy_kwh']:.2f} | {_pct(vs_t)} | {_pct(vs_o)} | "
                f"{r['fallback_fraction']:.3f} | {r['solver_fallbacks']} | "
                f"{_ms(r['solve_time_ms'])} |")
        lines.append("")
    lines += ["## Targets (PICNN-MPC)", "",
              "| period | scenario | violation <= thermostat | energy vs thermostat <= -20 % | "
              "energy within 15 % of oracle at comparable comfort | the same against the "
              "1200 s oracle | no solver fallback | solve p95 [ms] |",
              "|---|---|---|---|---|---|---|---|"]

    def mark(ok: bool) -> str:
        return "yes" if ok else "**no**"

    def versus(o: dict[str, Any] | None) -> str:
        if o is None:
            return "-"
        comfort = "" if o["comparable_comfort"] else ", comfort not comparable"
        return (f"{mark(o['met'])} ({_pct(o['value'])}; {o['picnn_violation_kh']:.2f} / "
                f"{o['oracle_violation_kh']:.2f} K h{comfort})")

    for t in document["targets"]:
        v, s = t.get("violation_vs_thermostat"), t.get("energy_vs_thermostat")
        p95 = ", ".join(f"{k} {v:.0f}" for k, v in t["solve_p95_ms"].items() if v is not None)
        lines.append(
            f"| {t['period']} | {t['scenario']} | "
            + ("-" if v is None else f"{mark(v['met'])} ({v['picnn_kh']:.2f} vs "
               f"{v['thermostat_kh']:.2f})")
            + " | " + ("-" if s is None else f"{mark(s['met'])} ({_pct(s['value'])})")
            + f" | {versus(t.get('energy_vs_oracle'))} | "
            f"{versus(t.get('energy_vs_oracle_1200s'))} | "
            f"{mark(t['solver_fallbacks']['met'])} | {p95} |")
    lines += ["", f"Wall time {document['wall_s']} s.", ""]
    return "\n".join(lines)


def comparison_figures(config: ExperimentConfig, periods: Sequence[Period],
                       tasks: Sequence[RunTask]) -> list[Path]:
    """DIR/<period>-<scenario>.png: every controller of the period on the same axes."""
    from service.backtest.figures import plot_comparison
    from service.config import RoomSettings

    band = RoomSettings(name="room").comfort_band("Europe/Zurich")
    paths = []
    for period in periods:
        for scenario in config.scenarios:
            runs = {t.controller: read_minutes(Path(t.out) / "minutes.csv") for t in tasks
                    if t.period == period.name and t.scenario == scenario}
            if not runs:
                continue
            path = config.out / f"{period.name}-{scenario}.png"
            plot_comparison(runs, band, f"{period.name} ({period.season}), {scenario}: "
                            f"{', '.join(runs)}", path)
            paths.append(path)
    return paths
