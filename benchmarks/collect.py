"""Collection speed: routes/minute with a worker pool, simulation steps/s and recorded frames/s per core, and the
split of one worker's time by stage.

    python benchmarks/collect.py                       # 40 routes of 400 m on 2 workers, then a 6-route stage split
    python benchmarks/collect.py --routes 1000         # the issue's target run (1000 routes, 2 workers)
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

from promptdrive.collector.backends.base import make_backend
from promptdrive.collector.collect import collect, format_table, summarise
from promptdrive.collector.config import CollectConfig, plan_routes
from promptdrive.collector.runner import StageTimes, run_route
from promptdrive.collector.towns import TOWNS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--routes", type=int, default=40, help="routes in the pool run")
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    p.add_argument("--route-length", type=float, default=400.0, help="mean route length [m]")
    p.add_argument("--sim", default="sumo", help="sumo | highway")
    p.add_argument("--sensors", default="all", help="none | camera | lidar | all")
    p.add_argument("--split-routes", type=int, default=6, help="routes in the single-process stage split")
    p.add_argument("--keep", type=Path, default=None, help="keep the run in this folder")
    args = p.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, {platform.system()} {platform.release()}")

    out = args.keep or Path(tempfile.mkdtemp(prefix="pd-bench-")) / "run"
    config = CollectConfig(routes=args.routes, simulator=args.sim, route_length=args.route_length, seed=0,
                           sensors=args.sensors)
    # Towns are built (and cached) before the clock starts.
    for town in config.towns:
        preparer = make_backend(args.sim)
        preparer.prepare(TOWNS[town])
        preparer.close()
    start = time.perf_counter()
    rows = collect(config, out, args.workers, quiet=True)
    wall = time.perf_counter() - start
    ticks = sum(r["ticks"] for r in rows)
    frames = sum(r["frames"] for r in rows)
    busy = sum(r["wall_time_s"] for r in rows)  # seconds of worker time
    size = sum(f.stat().st_size for f in (out / "routes").glob("*.mcap"))
    print(f"\npool run: {len(rows)} routes x ~{args.route_length:.0f} m, {args.workers} workers ({args.sim}, "
          f"sensors {args.sensors})")
    print(f"  wall time            {wall:8.1f} s")
    print(f"  routes/minute        {60 * len(rows) / wall:8.1f}")
    print(f"  sim steps/s per core {ticks / busy:8.0f}   ({ticks} steps of 0.05 s)")
    print(f"  frames/s per core    {frames / busy:8.1f}   ({frames} frames recorded at 2 Hz)")
    print(f"  log size             {size / frames / 1024:8.2f} KB/frame ({size / 2**20:.1f} MB)")
    print(f"  1000 routes would take {1000 / (len(rows) / wall) / 60:.1f} min on {args.workers} workers")
    print(format_table(summarise(rows)))

    if args.split_routes <= 0:
        return
    # Stage split in one process, on the first routes of the same plan.
    backend = make_backend(args.sim)
    times = StageTimes()
    split_dir = Path(tempfile.mkdtemp(prefix="pd-split-"))
    for spec in plan_routes(config)[: args.split_routes]:
        run_route(backend, spec, config, "split", split_dir / f"{spec.name}.mcap", times)
    backend.close()
    total = sum(times.seconds.values())
    print(f"\nstage split over {args.split_routes} routes in one process ({total:.1f} s):")
    for stage, sec in sorted(times.seconds.items(), key=lambda kv: -kv[1]):
        print(f"  {stage:<10} {100 * sec / total:5.1f} %  {sec:6.2f} s")
    shutil.rmtree(split_dir, ignore_errors=True)
    if args.keep is None:
        shutil.rmtree(out.parent, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
