"""Plots of backtests, after the paper's Figures 6 and 7: room temperature with the comfort band,
the duty cycle, ambient temperature and irradiance, one above the other on local time.

Grey spans mark lost actuator connections (the gateway's thermostat acts), orange ones blinds
opened by wind; the duty cycle is the valve's open share of every 20-minute period, whoever set
it.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray

from models.control.comfort import ComfortBand
from models.timebase import BASE_PERIOD_S
from service.backtest.loop import BacktestRun, MinuteSeries

COLOURS = {"picnn-mpc": "tab:blue", "ficnn-mpc": "tab:green", "mpc": "tab:blue",
           "thermostat": "tab:red", "oracle": "black", "oracle-1200s": "tab:grey"}


def _local(times_s: NDArray[np.int64], zone: str) -> list[datetime]:
    tz = ZoneInfo(zone)
    return [datetime.fromtimestamp(int(t), tz=tz).replace(tzinfo=None) for t in times_s]


def period_duty(minutes: MinuteSeries) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """(period starts, mean open share) of every whole 20-minute period of the run."""
    per = BASE_PERIOD_S // 60
    n = len(minutes) // per
    share = minutes.open_fraction[: n * per].reshape(n, per).mean(axis=1)
    starts = minutes.time_s[: n * per : per] - 60
    return starts, share


def _spans(ax: Any, times: list[datetime], mask: NDArray[np.bool_], colour: str,
           label: str) -> None:
    if not mask.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    first = True
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(times[a], times[min(b, len(times) - 1)], color=colour, alpha=0.25, lw=0,
                   label=label if first else None)
        first = False


def _setup_axes(title: str) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(11, 8.5), sharex=True,
                             gridspec_kw={"height_ratios": [3, 1.6, 1.2, 1.2]})
    fig.suptitle(title, fontsize=10)
    return fig, axes


def _band_and_weather(axes: Any, minutes: MinuteSeries, band: ComfortBand,
                      times: list[datetime]) -> None:
    m = minutes
    lower, upper = band.bounds(m.time_s)
    axes[0].plot(times, upper, "k--", lw=1.0, label="comfort band")
    axes[0].plot(times, lower, "k--", lw=1.0)
    _spans(axes[0], times, m.connection_lost, "grey", "actuators lost")
    _spans(axes[0], times, m.blinds_open, "tab:orange", "blinds open")
    axes[2].plot(times, m.ambient_c, color="tab:purple", lw=0.8)
    axes[2].set_ylabel("ambient [°C]")
    axes[3].plot(times, m.solar_w_m2, color="tab:orange", lw=0.8)
    axes[3].set_ylabel("irradiance\n[W/m²]")
    axes[0].set_ylabel("room [°C]")
    axes[1].set_ylabel("duty cycle [-]")
    axes[1].set_ylim(-0.05, 1.05)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[3].set_xlabel(f"local time ({band.timezone})")


def plot_run(run: BacktestRun, kpi: Mapping[str, Any], path: Path, label: str = "") -> None:
    """DIR/run.png of one backtest."""
    import matplotlib.pyplot as plt

    spec = run.spec
    m = run.minutes
    band = spec.room.comfort_band(spec.timezone)
    times = _local(m.time_s, spec.timezone)
    name = label or spec.controller
    title = (f"{name}: {kpi['comfort_violation_kh']:.2f} Kh violation, "
             f"cooling {kpi['cooling_energy_kwh']:.2f} kWh, heating "
             f"{kpi['heating_energy_kwh']:.2f} kWh, fallback {kpi['fallback_fraction']}")
    fig, axes = _setup_axes(title)
    _band_and_weather(axes, m, band, times)
    colour = COLOURS.get(name, "tab:blue")
    axes[0].plot(times, m.room_c, color=colour, lw=1.0, label="room temperature")
    starts, share = period_duty(m)
    axes[1].step(_local(starts, spec.timezone), share, where="post", color=colour, lw=0.8)
    axes[0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_comparison(runs: Mapping[str, MinuteSeries], band: ComfortBand, title: str,
                    path: Path) -> None:
    """One figure of a period: every controller's room temperature and duty on the same axes
    (the runs share the period, so the weather and the events are those of the first)."""
    import matplotlib.pyplot as plt

    names = list(runs)
    first = runs[names[0]]
    times = _local(first.time_s, band.timezone)
    fig, axes = _setup_axes(title)
    _band_and_weather(axes, first, band, times)
    for name in names:
        minutes = runs[name]
        colour = COLOURS.get(name)
        axes[0].plot(_local(minutes.time_s, band.timezone), minutes.room_c, lw=0.9,
                     color=colour, label=name)
        starts, share = period_duty(minutes)
        axes[1].step(_local(starts, band.timezone), share, where="post", lw=0.7, color=colour,
                     alpha=0.8, label=name)
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
