"""Describe speed: frames/s per core compiling logs into a corpus (text only, and with the sensor columns copied),
MB/s written, and peak memory as the corpus grows.

    python benchmarks/describe.py                 # collects 8 routes once (cached in /tmp), then describes them
"""

from __future__ import annotations

import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.descriptor.describe import describe_run

RUN = Path(tempfile.gettempdir()) / "pd-bench-describe" / "run"


def main() -> None:
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; one process")
    for sensors in ("none", "all"):
        run = RUN.with_name(f"run-{sensors}")
        collect(CollectConfig(routes=8, towns=["grid-v1", "spider-v1"], seed=0, sensors=sensors), run, 2, quiet=True)
        out = Path(tempfile.mkdtemp(prefix="pd-bench-corpus-")) / "corpus"
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        start = time.perf_counter()
        info = describe_run(run, out, quiet=True)
        wall = time.perf_counter() - start
        rows = sum(info.counts.values())
        size = sum(s["bytes"] for s in info.shards) / 2**20
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        label = "text only" if sensors == "none" else "with camera, range image and BEV columns"
        print(f"{label:<42} {rows / wall:8.0f} frames/s  {size / wall:6.1f} MB/s written  "
              f"({rows} frames, {size:.1f} MB, {wall:.2f} s); peak RSS {peak:.0f} MB (was {rss_before:.0f})")
        shutil.rmtree(out.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
