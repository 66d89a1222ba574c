"""One ``serve`` process controlling 1, 10 and 100 rooms, against a real mosquitto, in simulated
time: ``python benchmarks/bench_load.py [--out out/bench/load.json]``.

Every room has a cycle every 20 minutes (the rooms share one trained model pair); their sensors
come from one fast publisher in this process (five signals per room every five simulated
minutes, a forecast per room every period), so the controller does all of a real site's work:
parsing and checking the messages, a decision per room, its command, the store.

Measured, from outside the process:

- per period, the wall time from the cycle instant (the scheduler's wake-up) until the last
  room's command has reached a subscriber on the broker: that is the time all rooms' cycles
  take; 60 s is the target for 100 rooms;
- for one room, the same per cycle over a simulated week: p50, p95 and p99 of the latency from
  wake-up to the command on the broker (target p99 < 300 ms);
- the resident memory of ``serve`` (VmRSS), sampled through the run: how it grows with rooms,
  and where one room stands after a simulated week (target < 200 MB).

The speed of each run is chosen so that a period's wall time leaves room for every cycle
(``--speeds``). Prints and writes JSON, and a plot beside it. The machine is shared: the load
average at the start of each run is reported with it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the harness that runs serve in the tests

import paho.mqtt.client as mqtt  # noqa: E402
from paho.mqtt.enums import CallbackAPIVersion  # noqa: E402

from contract_gateway import ContractGateway  # noqa: E402
from local_broker import Mosquitto  # noqa: E402
from service.store import Store  # noqa: E402
from service.topics import forecast_payload, sensor_payload  # noqa: E402
from service_harness import (  # noqa: E402
    Recorder,
    Serve,
    TimeBase,
    free_port,
    seed_history,
    train_model_pair,
    write_config,
)

START = "2021-07-05T00:00:00Z"
SENSOR_STEP_S = 300
PERIOD_S = 1200
#: wall seconds the service takes to start, at most: the seeded history reaches this far ahead,
#: so that at its start the service finds a day of history up to its present (at 4800x, 8 s are
#: eleven simulated hours)
STARTUP_WALL_S = 8.0


class LoadSource:
    """Sensors and forecasts of ``rooms`` rooms, on the simulated clock, one MQTT client."""

    def __init__(self, port: int, bases: list[str], clock: TimeBase) -> None:
        self.bases, self.clock = bases, clock
        self.client = mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2,
                                  client_id=f"load-source-{os.getpid()}", protocol=mqtt.MQTTv5)
        self.client.max_queued_messages_set(0)
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.sent = 0

    def start(self) -> LoadSource:
        self._forecast(math.floor(self.clock.now_s() / PERIOD_S) * PERIOD_S)
        self._thread.start()
        return self

    def _forecast(self, t0: float) -> None:
        ends = [t0 + PERIOD_S * k for k in range(1, 76)]
        payload = forecast_payload(ends, [round(ContractGateway.ambient_c(e), 3) for e in ends],
                                   [round(ContractGateway.solar_w_m2(e - 600), 2) for e in ends])
        for base in self.bases:
            self.client.publish(f"{base}/forecast/weather", payload, qos=0)
            self.sent += 1

    def _run(self) -> None:
        # stamped 20 s past the step: no reading lands on a cycle instant
        t = math.floor(self.clock.now_s() / SENSOR_STEP_S) * SENSOR_STEP_S + 20
        while not self._stop.is_set():
            wait = self.clock.wall_s_for(t) - time.time()
            if wait > 0 and self._stop.wait(wait):
                return
            room_c = 24.6 + 0.5 * math.sin(2 * math.pi * t / 86400)
            values = {"room_temperature": room_c, "neighbor_temperature": 24.0,
                      "ambient_temperature": ContractGateway.ambient_c(t),
                      "solar_irradiance": ContractGateway.solar_w_m2(t), "heat_energy": -0.01}
            payloads = {n: sensor_payload(round(v, 4), t) for n, v in values.items()}
            for base in self.bases:
                for name, payload in payloads.items():
                    self.client.publish(f"{base}/sensor/{name}", payload, qos=0)
                    self.sent += 1
            if t % PERIOD_S == 620:
                self._forecast(t - 620)
            t += SENSOR_STEP_S

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.client.disconnect()
        self.client.loop_stop()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def run(rooms: int, speed: float, sim_days: float, models: list[Path], broker: Mosquitto,
        work: Path) -> dict[str, Any]:
    print(f"{rooms} rooms at {speed:g}x for {sim_days:g} simulated days "
          f"({sim_days * 86400 / speed:.0f} s)", flush=True)
    work.mkdir(parents=True, exist_ok=True)
    names = [f"r{i:03d}" for i in range(rooms)]
    bases = [f"icnn-mpc/load/{n}" for n in names]
    clock = TimeBase.now(START, speed)
    store = work / "store.sqlite"
    ready_s = clock.start_s + STARTUP_WALL_S * speed
    for name in names:
        # rows beyond the service's present at its start are not read; the cycles replace them
        seed_history(store, name, ready_s, hours=25 + STARTUP_WALL_S * speed / 3600,
                     room_c=24.6, ambient_c=ContractGateway.ambient_c,
                     solar_w_m2=ContractGateway.solar_w_m2)
    api_port = free_port()
    config = write_config(
        work / "controller.toml", broker_port=broker.port, api_port=api_port, store=store,
        site="load", rooms=[{"name": n, "base": b, "models": [str(p) for p in models],
                             "max_heat_kwh": 0.25, "sensor_interval_s": SENSOR_STEP_S}
                            for n, b in zip(names, bases, strict=True)])
    recorder = Recorder("127.0.0.1", broker.port, ["icnn-mpc/load/+/valve/command"])
    load_average = os.getloadavg()[0]
    serve = Serve(config, clock, api_port, work / "serve.log")
    rss: list[tuple[float, float]] = []
    try:
        serve.wait_healthy(60)
        # from the clock's start (the seeding included) to a healthy service, wall s: beyond
        # STARTUP_WALL_S the seeded history ends before the service's present
        startup_wall_s = time.time() - clock.anchor_wall_s
        source = LoadSource(broker.port, bases, clock).start()
        begin_s = clock.now_s()
        end_s = begin_s + sim_days * 86400
        while clock.now_s() < end_s:
            assert serve.proc.poll() is None, serve.output()[-3000:]
            rss.append((clock.now_s() - begin_s, rss_mb(serve.proc.pid)))
            time.sleep(min(2.0, max(0.1, clock.wall_s_for(end_s) - time.time())))
        metrics = serve.metrics()
        source.stop()
    finally:
        serve.stop()
        time.sleep(0.5)
        recorder.close()
    arrival = {}
    for topic, payload, wall in recorder.messages:
        room = topic.split("/")[2]
        arrival[(room, int(json.loads(payload)["seq"]))] = wall
    s = Store(store)
    decisions = {n: s.decisions(n, int(begin_s), int(end_s)) for n in names}
    s.close()
    instants = sorted({d.time_s for ds in decisions.values() for d in ds})
    expected = math.floor(end_s / PERIOD_S) - math.floor(begin_s / PERIOD_S)
    per_period, latencies, fallbacks = [], [], 0
    fallback_reasons: dict[str, int] = {}
    fallback_hours: list[float] = []  # when the fallbacks fell, simulated h after the start
    statuses: dict[str, int] = {}  # the MPC's solve statuses (time_limit: cut by the budget)
    for t0 in instants[2:]:  # the first two: sensors still arriving
        lags = []
        for name in names:
            mine = [d for d in decisions[name] if d.time_s == t0]
            if mine and (name, mine[0].seq) in arrival:
                lags.append(arrival[(name, mine[0].seq)] - clock.wall_s_for(t0))
                if mine[0].status is not None:
                    statuses[mine[0].status] = statuses.get(mine[0].status, 0) + 1
                if mine[0].mode != "mpc":
                    fallbacks += 1
                    reason = mine[0].reason.split(":")[0]
                    fallback_reasons[reason] = fallback_reasons.get(reason, 0) + 1
                    fallback_hours.append(round((t0 - begin_s) / 3600, 2))
        if len(lags) == rooms:
            per_period.append(max(lags))
            latencies += lags
    sums = {k: v for k, v in metrics.items() if k.startswith("icnn_mpc_site_cycle_seconds_")}
    result = {
        "rooms": rooms, "speed": speed, "simulated_days": sim_days,
        "load_average_at_start": round(load_average, 2),
        "periods_expected": expected, "periods_served": len(instants),
        "periods_measured": len(per_period),
        "fallback_share": fallbacks / max(1, len(latencies)),
        "fallback_reasons": fallback_reasons,
        "fallback_hours": sorted(set(fallback_hours)),
        "solve_statuses": statuses,
        "startup_wall_s": round(startup_wall_s, 2),
        "startup_margin_wall_s": STARTUP_WALL_S,
        "messages_sent": source.sent,
        "all_rooms_cycle_s": _stats(per_period),
        "site_cycle_in_process_mean_s": sums["icnn_mpc_site_cycle_seconds_sum"]
        / max(1.0, sums["icnn_mpc_site_cycle_seconds_count"]),
        "room_latency_ms": {k: 1000 * v for k, v in _stats(latencies).items()},
        "rss_mb": {"start": rss[0][1], "end": rss[-1][1], "max": max(r for _, r in rss)},
        "rss_trace": [(round(t / 3600, 2), round(r, 1)) for t, r in rss],
    }
    print(json.dumps({k: v for k, v in result.items() if k != "rss_trace"}, indent=1),
          flush=True)
    return result


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": math.nan, "p95": math.nan, "p99": math.nan, "max": math.nan}
    a = np.array(values)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "mean": float(statistics.fmean(values))}


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    rooms = [r["rooms"] for r in results]
    for key, style in (("p50", "o-"), ("p95", "s--"), ("max", "^:")):
        a.plot(rooms, [r["all_rooms_cycle_s"][key] for r in results], style, label=key)
    a.axhline(60, color="red", lw=0.8, label="target 60 s")
    a.set(xscale="log", yscale="log", xlabel="rooms in one process",
          ylabel="all rooms' cycles per period, s (wall)",
          title="wake-up to the last command on the broker")
    a.legend()
    for r in results:
        t, mb = zip(*r["rss_trace"], strict=True)
        b.plot(t, mb, label=f"{r['rooms']} rooms, {r['simulated_days']:g} d")
    b.axhline(200, color="red", lw=0.8, label="target 200 MB")
    b.set(xlabel="simulated hours", ylabel="RSS of serve, MB", title="memory")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench" / "load.json")
    parser.add_argument("--models", type=Path, default=REPO / "out" / "bench" / "models",
                        help="folder of m20.json and m180.json (trained there if missing)")
    parser.add_argument("--rooms", default="1,10,100")
    parser.add_argument("--speeds", default="4800,1200,300",
                        help="simulated seconds per wall second, per room count")
    parser.add_argument("--week-days", type=float, default=7.0,
                        help="simulated days of the one-room run (the latency and the week)")
    args = parser.parse_args()
    models = [args.models / "m20.json", args.models / "m180.json"]
    if not all(p.exists() for p in models):
        args.models.mkdir(parents=True, exist_ok=True)
        models = train_model_pair(args.models)
    counts = [int(x) for x in args.rooms.split(",")]
    speeds = [float(x) for x in args.speeds.split(",")]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        broker = Mosquitto(Path(tmp), persistence=False)
        try:
            for rooms, speed in zip(counts, speeds, strict=True):
                days = args.week_days if rooms == 1 else 1.0
                results.append(run(rooms, speed, days, models, broker,
                                   Path(tmp) / f"rooms-{rooms}"))
        finally:
            broker.stop()
    one = next((r for r in results if r["rooms"] == 1), None)
    document = {
        "cpu_count": os.cpu_count(),
        "runs": results,
        "summary": {
            "all_rooms_cycle_p95_s": {r["rooms"]: r["all_rooms_cycle_s"]["p95"]
                                      for r in results},
            "rss_max_mb": {r["rooms"]: r["rss_mb"]["max"] for r in results},
            "one_room_latency_ms": None if one is None else one["room_latency_ms"],
            "one_room_rss_after_simulated_days_mb": None if one is None else
            {"days": one["simulated_days"], "rss_mb": one["rss_mb"]["end"]},
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=1) + "\n")
    plot(results, args.out.with_suffix(".png"))
    print(json.dumps(document["summary"], indent=1))


if __name__ == "__main__":
    main()
