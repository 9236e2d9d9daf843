"""Describe speed: frames/s per core compiling logs into a corpus (text only; with the camera and range image
copied, the default; and with the BEV made as well, --bev), MB/s written, and peak memory at two corpus sizes (it
should not grow with the corpus).

    python benchmarks/describe.py                        # 8 and 32 routes, one worker (runs cached in /tmp)
    python benchmarks/describe.py --workers 2 --sizes 32 # two worker processes (and the parent that writes)
    python benchmarks/describe.py --sensors all,bev      # the sensor columns without and with the BEV
    python benchmarks/describe.py --profile --sizes 32   # where a frame's time goes, stage by stage

Each build runs in a child process of its own, so its peak RSS (ru_maxrss) is that build's: the parent, which
writes the shards, and the largest worker. frames/s per core = frames / wall / workers; frames per CPU second
counts every process of the build (the parent too), which is the figure to compare between worker counts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CACHE = Path(tempfile.gettempdir()) / "pd-bench-describe-v2"  # logs of log format 2
TOWNS = ["grid-v1", "spider-v1"]


def run_folder(routes: int, sensors: str) -> Path:
    """A run of `routes` routes (seed 0, grid-v1 and spider-v1), collected once and cached."""
    from promptdrive.collector.collect import collect
    from promptdrive.collector.config import CollectConfig

    run = CACHE / f"run-{sensors}-{routes}"
    collect(CollectConfig(routes=routes, towns=TOWNS, seed=0, sensors=sensors), run, 2, quiet=True)
    return run


def child(run: Path, workers: int, bev: bool) -> None:
    """Describe `run` once and print what it took as JSON (run in a fresh process)."""
    from promptdrive.descriptor.describe import Sampling, build_corpus

    out = Path(tempfile.mkdtemp(prefix="pd-bench-corpus-")) / "corpus"
    start, cpu = time.perf_counter(), os.times()
    build = build_corpus(run, out, quiet=True, workers=workers, sampling=Sampling(bev=bev))
    wall, end = time.perf_counter() - start, os.times()
    shutil.rmtree(out.parent, ignore_errors=True)
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    print(json.dumps({
        "frames": build.frames, "bytes": sum(s["bytes"] for s in build.info.shards), "wall": wall,
        "cpu": (end.user - cpu.user) + (end.system - cpu.system) + (end.children_user - cpu.children_user)
        + (end.children_system - cpu.children_system),
        "rss_parent_mb": me.ru_maxrss / 1024, "rss_worker_mb": kids.ru_maxrss / 1024,
    }))


# The stages of a build, timed by wrapping these functions (generators are timed at each item they yield).
STAGES = [  # (module, attribute, label, is a generator)
    ("descriptor.describe", "describe_log", "describe a log (worker), of which:", False),
    ("collector.reader", "RouteLog.frames", "  read the log's frames (zstd, CRC, JSON)", True),
    ("descriptor.describe", "facts_of", "  facts of a frame", False),
    ("descriptor.render", "Renderer.render", "  render the three templates (sandboxed Jinja)", False),
    ("descriptor.describe", "corpus_row", "  the row's columns", False),
    ("descriptor.describe", "rows_to_batch", "  rows to an Arrow batch", False),
    ("descriptor.describe", "full_batches", "copy the sensor messages from the log (parent)", True),
    ("datasets.format", "ShardWriter.add_batch", "Parquet encoding and zstd (parent)", False),
    ("descriptor.describe", "write_card", "the dataset card and its plots (once)", False),
]


def profile(run: Path) -> None:
    """Describe `run` once in this process, one worker, and print the time of each stage per frame."""
    import importlib

    from promptdrive.descriptor.describe import Sampling, build_corpus

    spent: dict[str, float] = {}

    def timed(fn, label, generator):
        def call(*a, **k):
            start = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[label] = spent.get(label, 0.0) + time.perf_counter() - start

        def items(*a, **k):
            it = fn(*a, **k)
            while True:
                start = time.perf_counter()
                try:
                    item = next(it)
                except StopIteration:
                    return
                finally:
                    spent[label] = spent.get(label, 0.0) + time.perf_counter() - start
                yield item
        return items if generator else call

    for module, attribute, label, generator in STAGES:
        owner = importlib.import_module(f"promptdrive.{module}")
        *path, name = attribute.split(".")
        for part in path:
            owner = getattr(owner, part)
        setattr(owner, name, timed(getattr(owner, name), label, generator))
    out = Path(tempfile.mkdtemp(prefix="pd-bench-corpus-")) / "corpus"
    start = time.perf_counter()
    frames = build_corpus(run, out, quiet=True, workers=1, sampling=Sampling()).frames
    wall = time.perf_counter() - start
    shutil.rmtree(out.parent, ignore_errors=True)
    print(f"{run.name}: {frames} frames in {wall:.2f} s, {frames / wall:.0f} frames/s (one process)")
    for _, _, label, _ in STAGES:
        print(f"  {label:<52} {spent.get(label, 0.0):6.2f} s {spent.get(label, 0.0) / frames * 1e6:6.0f} µs/frame")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="8,32", help="comma-separated corpus sizes [routes]")
    p.add_argument("--workers", type=int, default=1, help="worker processes describing logs")
    p.add_argument("--sensors", default="none,all", help="comma-separated: none (text only), all (camera and "
                   "range image columns) and/or bev (all, and the BEV column made)")
    p.add_argument("--profile", action="store_true", help="time each stage of one build per frame instead")
    p.add_argument("--child", nargs=3, metavar=("RUN", "WORKERS", "BEV"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(Path(args.child[0]), int(args.child[1]), args.child[2] == "bev")
        return
    if args.profile:
        for sensors in args.sensors.split(","):
            for routes in (int(s) for s in args.sizes.split(",")):
                profile(run_folder(routes, "none" if sensors == "none" else "all"))
        return
    load = os.getloadavg()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; {args.workers} worker(s); load average before: {load[0]:.2f} {load[1]:.2f}")
    print(f"{'corpus':<44} {'frames':>7} {'wall s':>7} {'fps':>6} {'fps/core':>8} {'f/CPU-s':>7} {'MB/s':>6} "
          f"{'KB/frame':>8} {'RSS parent':>10} {'RSS worker':>10}")
    labels = {"none": "text only", "all": "with camera and range image", "bev": "with camera, range image and BEV"}
    for sensors in args.sensors.split(","):
        for routes in (int(s) for s in args.sizes.split(",")):
            run = run_folder(routes, "none" if sensors == "none" else "all")
            res = subprocess.run([sys.executable, __file__, "--child", str(run), str(args.workers), sensors],
                                 capture_output=True, text=True, check=True)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            label = f"{labels[sensors]}, {routes} routes"
            mb = r["bytes"] / 2**20
            worker = f"{r['rss_worker_mb']:7.0f} MB" if args.workers > 1 else "         -"
            print(f"{label:<44} {r['frames']:7d} {r['wall']:7.2f} {r['frames'] / r['wall']:6.0f} "
                  f"{r['frames'] / r['wall'] / args.workers:8.0f} {r['frames'] / r['cpu']:7.0f} {mb / r['wall']:6.1f} "
                  f"{r['bytes'] / r['frames'] / 1024:8.2f} {r['rss_parent_mb']:7.0f} MB {worker}")
    load = os.getloadavg()
    print(f"load average after: {load[0]:.2f} {load[1]:.2f}")


if __name__ == "__main__":
    main()
