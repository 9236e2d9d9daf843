"""Training speed (tiny preset): samples/s of the loader alone (decode JPEG + LiDAR -> pillars + augmentation), of
training alone (batches already in memory), and of the two together as pd-train runs them. The loader should
deliver at least 3× what training consumes.

    python benchmarks/train.py [--routes 8] [--batch-size 8] [--steps 20]
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import tempfile
import time
from pathlib import Path

import torch
from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.descriptor.describe import describe_run
from promptdrive.trainer.data import DRIVER_COLUMNS, LM_COLUMNS, CorpusStream, make_loader
from promptdrive.trainer.driver import DrivingModel, driver_loss
from promptdrive.trainer.lm import MultiModalLM, TinyCausalLM, train_tokenizer
from promptdrive.trainer.loop import corpus_texts
from promptdrive.trainer.presets import PRESETS
from promptdrive.trainer.rl import rl_loss

ROOT = Path(tempfile.gettempdir()) / "pd-bench-train"


def corpus(routes: int) -> Path:
    run, out = ROOT / f"run-{routes}", ROOT / f"corpus-{routes}"
    if not (out / "info.json").is_file():
        collect(CollectConfig(routes=routes, towns=["grid-v1", "spider-v1"], seed=0, sensors="all"), run, 2,
                quiet=True)
        describe_run(run, out, quiet=True)
    return out


def loader_rate(data: Path, columns: list[str], batch: int, workers: int, samples: int) -> float:
    loader = make_loader(CorpusStream(data, "train", columns, batch, seed=0, augment_deg=20, workers=workers))
    it = iter(loader)
    next(it)  # workers started
    start, n = time.perf_counter(), 0
    while n < samples:
        n += len(next(it)["sample_id"])
    return n / (time.perf_counter() - start)


def train_rate(model, loss_of, batches, steps: int) -> float:
    """Samples/s of `steps` optimizer steps on the batches `batches` yields (after 3 warm-up steps)."""
    opt = torch.optim.AdamW(model.parameters(), 1e-3)
    samples = 0
    for k, batch in enumerate(itertools.islice(batches, steps + 3)):
        if k == 3:
            start = time.perf_counter()
        loss = loss_of(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        samples += len(batch["sample_id"]) if k >= 3 else 0
    return samples / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--routes", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    data = corpus(args.routes)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads); corpus {data} ")
    p = PRESETS["tiny"]
    b = args.batch_size
    loader = {}
    for workers in (0, 1, 2):
        loader[workers] = loader_rate(data, DRIVER_COLUMNS, b, workers, 30 * b)
        print(f"loader alone, {workers} worker processes{' (in the trainer)' if not workers else ''}: "
              f"{loader[workers]:7.1f} samples/s")
    torch.manual_seed(0)
    batches = list(itertools.islice(CorpusStream(data, "train", LM_COLUMNS, b, augment_deg=0, workers=0), 4))
    driver = DrivingModel(p.encoder)
    driver_step = lambda m, x: driver_loss(m(x), x)[0]
    d_rate = train_rate(driver, driver_step, itertools.cycle(batches), args.steps)
    tok = train_tokenizer(corpus_texts(data), p.lm.vocab_size)
    lm = MultiModalLM(p.encoder, TinyCausalLM(p.lm, len(tok)), tok)
    lm_step = lambda m, x: m(x)[0]
    l_rate = train_rate(lm, lm_step, itertools.cycle(batches), args.steps)
    print(f"training alone (batches in memory), tiny driver: {d_rate:7.1f} samples/s; tiny lm: {l_rate:7.1f} samples/s")
    # The reward-guided loss on the untrained LM: the worst case, every completion runs to the token limit.
    t = p.train
    start = time.perf_counter()
    for batch in batches[:2]:
        _, aux = lm(batch)
        rl_loss(lm, batch, aux, t.rl_samples, t.rl_rollouts, t.rl_clip, t.rl_max_new_tokens,
                torch.Generator().manual_seed(0))[0].backward()
    print(f"reward-guided loss, {t.rl_samples} rows x {t.rl_rollouts} rollouts per number, up to "
          f"{t.rl_max_new_tokens} new tokens (untrained LM): {(time.perf_counter() - start) / 2:.2f} s per step")
    print(f"loader (1 worker) / training: driver {loader[1] / d_rate:.1f}x, lm {loader[1] / l_rate:.1f}x "
          "(want >= 3x)")
    stream = CorpusStream(data, "train", DRIVER_COLUMNS, b, seed=1, augment_deg=20, workers=1)
    both = train_rate(DrivingModel(p.encoder), driver_step, iter(make_loader(stream)), args.steps)
    print(f"together as pd-train runs them (1 loader worker), tiny driver: {both:7.1f} samples/s "
          f"({both / d_rate:.0%} of training alone)")


if __name__ == "__main__":
    main()
