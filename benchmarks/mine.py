"""Mining speed against training speed, per core: the tiny driver trained a few steps on a corpus (its samples/s,
as pd-train measures it), then pd-mine over the same corpus's train split with that checkpoint (its frames/s).
One thread each, back to back, so both see the same machine.

    OMP_NUM_THREADS=1 python benchmarks/mine.py --data corpora/x [--steps 60] [--batch-size 64]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True, help="a pd-describe corpus")
    p.add_argument("--steps", type=int, default=60, help="training steps timed")
    p.add_argument("--batch-size", type=int, default=64, help="pd-mine's frames per forward pass")
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    from promptdrive.evaluator.mine import driver_predictor, mine
    from promptdrive.trainer.loop import read_metrics
    from promptdrive.trainer.pd_train import main as train

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"torch {torch.__version__}, 1 thread")
    tmp = Path(tempfile.mkdtemp(prefix="pd-bench-mine-"))
    try:
        started = time.perf_counter()
        assert train(["driver", "--data", str(args.data), "--out", str(tmp / "ck"), "--preset", "tiny", "--steps",
                      str(args.steps), "--quiet", "--workers", "0", "--train.log_every", "10"]) == 0
        train_wall = time.perf_counter() - started
        rows = read_metrics(tmp / "ck" / "metrics.jsonl")
        rates = [r["samples_per_s"] for r in rows if "samples_per_s" in r][1:]  # the first window warms up
        train_rate = sum(rates) / len(rates)
        predict, source, lidar = driver_predictor(str(tmp / "ck"))
        started = time.perf_counter()
        meta = mine(args.data, tmp / "mined", predict, batch_size=args.batch_size, lidar_input=lidar, source=source,
                    quiet=True)
        mine_wall = time.perf_counter() - started
        mine_rate = meta["rows"] / mine_wall
        print(json.dumps({"train_samples_per_s": round(train_rate, 1), "train_wall_s": round(train_wall, 1),
                          "mine_frames": meta["rows"], "mine_frames_per_s": round(mine_rate, 1),
                          "mine_wall_s": round(mine_wall, 1), "ratio": round(mine_rate / train_rate, 2)}))
        print(f"mining {mine_rate:.1f} frames/s against training {train_rate:.1f} samples/s per core: "
              f"{mine_rate / train_rate:.2f}x (target 5x)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
