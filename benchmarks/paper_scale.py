"""Paper scale end to end: `pd-collect --routes N --sensors all` (scenario events on) then `pd-describe`, as a user
runs them (each a child process), with the wall time and the CPU-seconds of every stage, what 1000 routes take at
that rate, and the profile of where the time goes (the collector's stages in one process, the describer's top
functions under cProfile).

    python benchmarks/paper_scale.py                    # the issue's run: 1000 routes, 2 workers
    python benchmarks/paper_scale.py --routes 100       # a tenth, projected to 1000
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import platform
import pstats
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_MIN = 12.0  # [min] collect + describe of 1000 routes on this 2-core machine (issue 26)


def child_cpu() -> float:
    """CPU-seconds (user + system) of the children reaped so far, their own children included."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def stage(name: str, argv: list[str]) -> dict:
    cpu, start = child_cpu(), time.perf_counter()
    subprocess.run(argv, check=True)
    return {"stage": name, "wall_s": time.perf_counter() - start, "cpu_s": child_cpu() - cpu}


def collector_split(routes: int, out: Path) -> list[tuple[str, float]]:
    """The collector's time by stage over the plan's first routes, in this process."""
    from promptdrive.collector.backends.base import make_backend
    from promptdrive.collector.config import CollectConfig, plan_routes
    from promptdrive.collector.runner import StageTimes, run_route

    config = CollectConfig(routes=routes, seed=0, sensors="all")
    backend, times = make_backend(config.simulator), StageTimes()
    (out / "routes").mkdir(parents=True)
    for spec in plan_routes(config):
        run_route(backend, spec, config, "split", out / "routes" / f"{spec.name}.mcap", times)
    backend.close()
    return sorted(times.seconds.items(), key=lambda kv: -kv[1])


def describer_profile(run: Path, out: Path, top: int = 12) -> str:
    """cProfile's top functions (own time) of describing `run` in this process, one worker."""
    from promptdrive.descriptor.describe import build_corpus

    profiler = cProfile.Profile()
    profiler.enable()
    build_corpus(run, out, quiet=True, workers=1)
    profiler.disable()
    text = io.StringIO()
    pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(top)
    return "\n".join(line for line in text.getvalue().splitlines() if line.strip())[:4000]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--routes", type=int, default=1000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--split-routes", type=int, default=4, help="routes of the in-process profile")
    p.add_argument("--keep", type=Path, default=None, help="keep the run and corpus in this folder")
    args = p.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; {args.routes} routes, {args.workers} workers, all sensors, scenario events")
    root = args.keep or Path(tempfile.mkdtemp(prefix="pd-paper-"))
    bin_dir = Path(sys.executable).parent
    # The towns are built (and cached) before the clock starts: a fresh machine builds them once.
    from promptdrive.collector.backends.base import make_backend
    from promptdrive.collector.config import CollectConfig
    from promptdrive.collector.towns import TOWNS

    for town in CollectConfig(routes=args.routes).towns:
        preparer = make_backend(TOWNS[town].backend)
        preparer.prepare(TOWNS[town])
        preparer.close()
    stages = [
        stage("collect", [str(bin_dir / "pd-collect"), "--routes", str(args.routes), "--sensors", "all",
                          "--workers", str(args.workers), "--out", str(root / "run"), "--quiet"]),
        stage("describe", [str(bin_dir / "pd-describe"), str(root / "run"), "--out", str(root / "corpus"),
                           "--workers", str(args.workers), "--quiet"]),
    ]
    frames = sum(json.loads((root / "corpus" / "info.json").read_text())["counts"].values())
    scale = 1000 / args.routes
    print("\n| stage | wall [s] | CPU [s] | CPU-s per 1000 routes | wall per 1000 routes [min] | frames per CPU-s |")
    print("|---|---|---|---|---|---|")
    for s in stages:
        print(f"| {s['stage']} | {s['wall_s']:.1f} | {s['cpu_s']:.1f} | {s['cpu_s'] * scale:.0f} | "
              f"{s['wall_s'] * scale / 60:.1f} | {frames / s['cpu_s']:.0f} |")
    wall = sum(s["wall_s"] for s in stages) * scale / 60
    cpu = sum(s["cpu_s"] for s in stages) * scale
    print(f"\n1000 routes: {wall:.1f} min wall ({cpu:.0f} CPU-s, {cpu / 60 / args.workers:.1f} min of {args.workers} "
          f"cores at full use), {frames * scale:.0f} frames; target {TARGET_MIN:.0f} min: "
          f"{'met' if wall <= TARGET_MIN else f'not met, {wall / TARGET_MIN:.2f}x'}")

    split = collector_split(args.split_routes, root / "split")
    total = sum(sec for _, sec in split)
    print(f"\ncollector, by stage, {args.split_routes} routes in one process ({total:.1f} s):")
    for name, sec in split:
        print(f"  {name:<10} {100 * sec / total:5.1f} %  {sec:6.2f} s")
    print(f"\ndescriber, top functions by own time ({args.split_routes} logs, one process):")
    print(describer_profile(root / "split", root / "split-corpus"))
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
