"""The evaluator's own overhead per tick: the same benchmark routes driven by the collector's runner (as pd-collect
drives them) and through pd-eval, with the expert and with a pass-through agent (tests/eval_agents.py StopsForever:
the sensor capture at the agent's rate and the agent call path are paid, not a model). One process, one core.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/eval_overhead.py --bench smoke --sensors all
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

from promptdrive.collector.backends.base import make_backend
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.runner import run_route
from promptdrive.common.definitions import TICK_HZ
from promptdrive.evaluator.agents import AgentSpec
from promptdrive.evaluator.benchmarks import BENCHMARKS, traffic_seed
from promptdrive.evaluator.run import evaluate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bench", default="smoke")
    p.add_argument("--sensors", default="all")
    args = p.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    bench = BENCHMARKS[args.bench]
    tmp = Path(tempfile.mkdtemp(prefix="pd-bench-eval-"))

    backends: dict = {}
    for rep in range(2):  # the first pass warms the simulator and the caches up; the second is timed
        ticks, started = 0, time.perf_counter()
        for route in bench.routes:
            backend = backends.setdefault(route.simulator, make_backend(route.simulator))
            config = CollectConfig(routes=1, simulator=route.simulator, towns=[route.town], seed=0,
                                   sensors=args.sensors, scenarios=bench.scenarios)
            row = run_route(backend, route, config, "bench", tmp / f"collect-{rep}-{route.index}.mcap",
                            traffic_seed=traffic_seed(route, 0))
            ticks += row["ticks"]
        collector = (time.perf_counter() - started) / ticks
    for b in backends.values():
        b.close()
    print(f"collector runner: {ticks} ticks, {collector * 1e3:.3f} ms per tick")

    # pd-eval with one worker runs in this process; its first evaluation starts its own simulator (warm-up).
    for k, name in enumerate(("expert", "expert", "tests.eval_agents:StopsForever")):
        started = time.perf_counter()
        results = evaluate(bench, AgentSpec(name), [0], tmp / f"{k}-{name.replace(':', '_')}", workers=1,
                           sensors=args.sensors, quiet=True)
        if k == 0:
            continue
        seconds = time.perf_counter() - started
        n = sum(round(r["meta"]["duration_game"] * TICK_HZ) for r in results["_checkpoint"]["records"])
        print(f"pd-eval {name}: {n} ticks, {seconds / n * 1e3:.3f} ms per tick, "
              f"{seconds / n / collector:.2f}x the collector's")


if __name__ == "__main__":
    main()
