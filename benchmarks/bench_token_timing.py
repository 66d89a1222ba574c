"""Does a wrong API token cost the same time as the right one?
``python benchmarks/bench_token_timing.py [--requests 2000] [--out out/bench/token_timing.json]``

Times ``service.api.security.token_matches`` in this process (the right token, wrong ones that
differ at the first or the last character, wrong lengths) and the round trip of an
authenticated request to a running ``serve`` (a DELETE of an override of an unknown room: 404
once the token is accepted, 401 when refused), the variants interleaved on one keep-alive
connection. The check: ``wrong_first`` and ``wrong_last`` are indistinguishable (Mann-Whitney).
Prints and writes JSON, with a plot beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the harness that runs serve in the tests

from service.api.security import token_matches  # noqa: E402
from service_harness import Serve, TimeBase, free_port, write_config  # noqa: E402

TOKEN = "bench-token-" + "k3v9" * 8


def variants(token: str) -> dict[str, str]:
    return {
        "right": token,
        "wrong_first": ("X" if token[0] != "X" else "Y") + token[1:],
        "wrong_last": token[:-1] + ("X" if token[-1] != "X" else "Y"),
        "wrong_short": token[:4],
        "wrong_long": token * 4,
    }


def compare_in_process(rounds: int, calls: int) -> dict[str, dict[str, float]]:
    """ns per call of token_matches, per variant: median and spread over rounds."""
    tokens = variants(TOKEN)
    per_round: dict[str, list[float]] = {name: [] for name in tokens}
    order = list(tokens)
    for _ in range(rounds):
        random.shuffle(order)
        for name in order:
            given = tokens[name]
            start = time.perf_counter_ns()
            for _ in range(calls):
                token_matches(given, TOKEN)
            per_round[name].append((time.perf_counter_ns() - start) / calls)
    return {name: {"median_ns": statistics.median(v), "p5_ns": float(np.percentile(v, 5)),
                   "p95_ns": float(np.percentile(v, 95))} for name, v in per_round.items()}


def over_http(requests: int, tmp: Path) -> tuple[dict[str, Any], dict[str, list[float]]]:
    api_port = free_port()
    config = write_config(tmp / "controller.toml", broker_port=free_port(), api_port=api_port,
                          store=tmp / "store.sqlite", site="bench",
                          sections={"api": {"max_auth_failures_per_minute": 10000}},
                          rooms=[{"name": "r"}])
    serve = Serve(config, TimeBase.now("2021-07-05T00:00:00Z", 1.0), api_port,
                  tmp / "serve.log", token=TOKEN)
    tokens = {k: v for k, v in variants(TOKEN).items()}
    times: dict[str, list[float]] = {name: [] for name in tokens}
    codes: dict[str, set[int]] = {name: set() for name in tokens}
    try:
        serve.wait_healthy()
        schedule = [name for name in tokens for _ in range(requests)]
        random.shuffle(schedule)
        for name in list(tokens) * 20:  # warm-up
            serve.http.delete("/rooms/none/override",
                              headers={"Authorization": f"Bearer {tokens[name]}"})
        for name in schedule:
            headers = {"Authorization": f"Bearer {tokens[name]}"}
            start = time.perf_counter()
            response = serve.http.delete("/rooms/none/override", headers=headers)
            times[name].append(1e6 * (time.perf_counter() - start))
            codes[name].add(response.status_code)
    finally:
        serve.stop()
    from scipy.stats import mannwhitneyu

    summary: dict[str, Any] = {}
    for name, t in times.items():
        summary[name] = {"status": sorted(codes[name]), "median_us": statistics.median(t),
                         "p5_us": float(np.percentile(t, 5)),
                         "p95_us": float(np.percentile(t, 95))}
    pairs = {}
    for a, b in (("wrong_first", "wrong_last"), ("wrong_first", "wrong_short"),
                 ("right", "wrong_first")):
        test = mannwhitneyu(times[a], times[b])
        pairs[f"{a}_vs_{b}"] = {
            "median_difference_us": summary[a]["median_us"] - summary[b]["median_us"],
            "mann_whitney_p": float(test.pvalue)}
    return {"requests_per_variant": requests, "variants": summary, "pairs": pairs}, times


def plot(times: dict[str, list[float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    high = max(float(np.percentile(t, 99)) for t in times.values())
    bins = np.linspace(0, high, 80)
    for name, t in times.items():
        ax.hist(t, bins=bins, histtype="step", label=name)
    ax.set_xlabel("round trip of DELETE /rooms/none/override, µs")
    ax.set_ylabel("requests")
    ax.set_title("API token: right and wrong tokens over HTTP")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=2000, help="per variant")
    parser.add_argument("--rounds", type=int, default=50)
    parser.add_argument("--calls", type=int, default=20000, help="per round")
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench" / "token_timing.json")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    in_process = compare_in_process(args.rounds, args.calls)
    with tempfile.TemporaryDirectory() as tmp:
        http, times = over_http(args.requests, Path(tmp))
    result = {"token_matches": in_process, "http": http}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    plot(times, args.out.with_suffix(".png"))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
