"""The Ray engine against the process pool on this machine: routes/minute of the same collection side by side, Ray's
start-up, its overhead per route, and the dispatch cost of an empty job (with a reused and a fresh worker process).

    python benchmarks/ray_engine.py                     # 16 routes of 200 m on 2 workers (about 1.5 minutes)
    python benchmarks/ray_engine.py --routes 40 --route-length 400
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import ray

from promptdrive.collector.backends.base import make_backend
from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.common.engine import map_jobs
from promptdrive.collector.towns import TOWNS


def _nothing(job):
    return job


def _timed(f) -> tuple[float, object]:
    start = time.perf_counter()
    value = f()
    return time.perf_counter() - start, value


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--routes", type=int, default=16)
    p.add_argument("--route-length", type=float, default=200.0, help="mean route length [m]")
    p.add_argument("--workers", type=int, default=2, help="pool processes, and the CPUs of the local Ray")
    p.add_argument("--empty-jobs", type=int, default=200, help="empty jobs for the dispatch cost")
    args = p.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} vCPUs, Python {platform.python_version()}, "
          f"Ray {ray.__version__}")

    config = CollectConfig(routes=args.routes, route_length=args.route_length, seed=0, towns=["grid-v1"])
    for town in config.towns:  # towns are built (and cached) before any clock starts
        preparer = make_backend(config.simulator)
        preparer.prepare(TOWNS[town])
        preparer.close()
    root = Path(tempfile.mkdtemp(prefix="pd-ray-bench-"))
    (root / "pool").mkdir()
    (root / "ray").mkdir()

    pool_s, rows = _timed(lambda: collect(config, root / "pool" / "run", args.workers, quiet=True))
    start_s, _ = _timed(lambda: ray.init(address="local", num_cpus=args.workers, include_dashboard=False,
                                         log_to_driver=False, logging_level="WARNING"))
    ray_s, ray_rows = _timed(lambda: collect(config, root / "ray" / "run", args.workers, quiet=True, engine="ray"))
    empty = list(range(args.empty_jobs))
    reused_s, _ = _timed(lambda: list(map_jobs(_nothing, empty, engine="ray")))
    fresh_s, _ = _timed(lambda: list(map_jobs(_nothing, empty[: max(1, len(empty) // 10)], engine="ray",
                                              ray_max_calls=1)))
    stop_s, _ = _timed(ray.shutdown)
    pool_empty_s, _ = _timed(lambda: list(map_jobs(_nothing, empty, workers=args.workers)))

    same = all((root / "pool" / "run" / "routes" / f.name).read_bytes() == f.read_bytes()
               for f in (root / "ray" / "run" / "routes").glob("*.mcap"))
    frames = sum(r["frames"] for r in rows)
    n = len(rows)
    print(f"\n{n} routes x ~{args.route_length:.0f} m (grid-v1, sensors all, {frames} frames), {args.workers} workers")
    print(f"{'':34}{'pool':>10}{'ray':>10}")
    print(f"{'wall time [s]':34}{pool_s:10.1f}{ray_s:10.1f}")
    print(f"{'routes/minute':34}{60 * n / pool_s:10.1f}{60 * n / ray_s:10.1f}")
    print(f"{'routes/minute with Ray start/stop':34}{'':10}{60 * n / (ray_s + start_s + stop_s):10.1f}")
    print(f"Ray start-up {start_s:.1f} s, shutdown {stop_s:.1f} s; overhead per route "
          f"{(ray_s - pool_s) / n:+.2f} s of wall time (run without start-up, against the pool's)")
    print(f"empty job: pool {1000 * pool_empty_s / len(empty):.1f} ms (with its start-up), "
          f"Ray {1000 * reused_s / len(empty):.1f} ms (worker reused), "
          f"{1000 * fresh_s / max(1, len(empty) // 10):.0f} ms (fresh worker, max_calls=1)")
    print(f"logs byte-identical: {same and len(ray_rows) == n}")


if __name__ == "__main__":
    main()
