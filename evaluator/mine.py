"""Error data from the base driving model (docs/mining.md): the driver run over every frame of a corpus split, its
outputs and their deviations from the expert, kept per sample id. Thresholds come later (ErrorRule), so they can
change without running the model again.

A mined folder holds `mined.parquet` (one row per sample: the driver's waypoints, its own controls, the controls
the waypoint controller makes of its waypoints, its uncertainty, and the deviations) and `mined.json` (the
checkpoint and its hash, the corpus and its version, the split, the row count). Mining resumes: parts of
PART_BATCHES batches are kept under `parts/` until the last one is written.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from promptdrive.common.controller import pid_controls
from promptdrive.common.errors import PromptDriveError
from promptdrive.common.outputs import OutputKind, atomic_path, claim_output, read_json_object
from promptdrive.datasets.mined import MINED_FORMAT, MINED_INFO, mined_rows, read_mined, write_mined

PART_BATCHES = 16  # batches per resumable part



PARTS_KEY = "key.json"  # in parts/: what the parts were mined from; it also marks parts/ as pd-mine's own


CLOSED_LOOP_KEY = "closed-loop.json"  # what a closed-loop mining runs with; it also marks the folder as pd-mine's


def _is_mined(folder: Path) -> bool:
    info = read_json_object(folder / MINED_INFO)
    return ((info or {}).get("format") == MINED_FORMAT or (folder / "parts" / PARTS_KEY).is_file()
            or (folder / CLOSED_LOOP_KEY).is_file())


MINED = OutputKind("mined folder", f"one holds the {MINED_INFO} of pd-mine", _is_mined)


def mine(data: str | Path, out: Path, predict, split: str = "train", batch_size: int = 32, lidar_input: str = "pillars",
         source: dict | None = None, quiet: bool = False) -> dict:
    """Run `predict(batch) -> {waypoints (B,4,2), controls (B,3), uncertainty (B,)}` (numpy) over the split and
    write the mined folder; resumes from its parts. Returns mined.json's content."""
    import torch

    from promptdrive.common import storage
    from promptdrive.trainer.data import DRIVER_COLUMNS, DRIVER_TASKS, CorpusStream, verified_corpus

    corpus = verified_corpus(data, (split,))
    out = claim_output(out, MINED, {"corpus (--data)": data})
    parts = out / "parts"
    # Parts are resumed only when mined from the same corpus, split, batch size and model; otherwise mined anew.
    key = {"corpus_info_sha256": storage.sha256(storage.join(data, "info.json")), "split": split,
           "batch_size": batch_size,
           "source": source or {}}
    if read_json_object(parts / PARTS_KEY) != key:
        shutil.rmtree(parts, ignore_errors=True)  # ours (it holds PARTS_KEY) or absent: claim_output checked out
        parts.mkdir(parents=True)
        (parts / PARTS_KEY).write_text(json.dumps(key, sort_keys=True))
    done = _finished_parts(parts, quiet)
    start = len(done) * PART_BATCHES
    stream = CorpusStream(data, split, DRIVER_COLUMNS, batch_size, 0, 0.0, lidar_input, infinite=False,
                          start_batch=start, workers=0, tasks=DRIVER_TASKS)  # a frame once, by its task-1 row
    total = stream.rows()
    rows, buffer, seen = sum(pq.ParquetFile(p).metadata.num_rows for p in done), [], 0
    started = time.perf_counter()
    with torch.no_grad():
        for batch in stream:
            pred = predict(batch)
            speeds = batch["speed"].numpy()
            buffer.append(mined_rows(list(batch["sample_id"]), pred["waypoints"], pred["controls"],
                                     pid_controls(pred["waypoints"], speeds), pred["uncertainty"],
                                     batch["waypoints"].numpy(), batch["controls"].numpy()))
            seen += len(speeds)
            if len(buffer) == PART_BATCHES:
                rows += _write_part(parts, len(done), buffer)
                done.append(parts / f"part-{len(done):05d}.parquet")
                buffer = []
            if not quiet:
                rate = seen / max(time.perf_counter() - started, 1e-9)
                left = (total - rows - sum(b.num_rows for b in buffer)) / max(rate, 1e-9)
                print(f"\rpd-mine: {rows + sum(b.num_rows for b in buffer)}/{total} frames, "
                      f"{rate:.0f} frames/s, ETA {left:.0f} s", end="", file=sys.stderr, flush=True)
    if buffer:
        rows += _write_part(parts, len(done), buffer)
        done.append(parts / f"part-{len(done):05d}.parquet")
    if not quiet:
        print(file=sys.stderr)
    table = pa.concat_tables([pq.read_table(p) for p in done])
    if table.num_rows != total:
        raise PromptDriveError(f"--out {out}: its parts hold {table.num_rows} rows where the split has {total} "
                               f"frames; remove {parts} and mine again")
    info = {"kind": "offline", "checkpoint": None, "checkpoint_sha256": None, "corpus": str(data),
            "corpus_version": corpus.version,
            "corpus_info_sha256": key["corpus_info_sha256"], "split": split,
            "frames_per_second": round(seen / max(time.perf_counter() - started, 1e-9), 1), **(source or {})}
    write_mined(out, table, info)
    shutil.rmtree(parts)
    return read_mined(out)[0]


def _finished_parts(parts: Path, quiet: bool) -> list[Path]:
    """The parts a resume keeps: part-00000, part-00001, ... up to the first missing or unreadable one. Those after
    a gap are removed (mined again): each part is a fixed run of batches, so rows past a gap would be misplaced."""
    done = []
    while True:
        path = parts / f"part-{len(done):05d}.parquet"
        try:
            pq.ParquetFile(path).metadata
        except (OSError, pa.ArrowException):
            break
        done.append(path)
    later = sorted(set(parts.glob("part-*.parquet")) - set(done))
    for path in later:
        path.unlink()
    if later and not quiet:
        print(f"pd-mine: {parts}: part-{len(done):05d}.parquet is missing or unreadable; it and what follows are "
              f"mined again ({len(later)} part file(s) removed)", file=sys.stderr)
    return done


def _write_part(parts: Path, k: int, buffer: list[pa.Table]) -> int:
    table = pa.concat_tables(buffer).combine_chunks()
    with atomic_path(parts / f"part-{k:05d}.parquet") as tmp:
        pq.write_table(table, tmp)
    return table.num_rows


def driver_predictor(ckpt: str, device: str = "cpu"):
    """A pd-train driver checkpoint as mine()'s predict, with what mined.json records of it."""
    import torch

    from promptdrive.common.hashing import sha256_of

    from promptdrive.trainer.driver import driven_plan

    from .agents import DriverAgent

    agent = DriverAgent(ckpt, device)

    def predict(batch: dict) -> dict:
        dev = {k: v.to(agent.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        o = agent.model(dev)
        # Its controls as a car applies them (what the driver+lm agent proposes to the LM, DriverAgent.predict).
        controls = np.clip(o["controls"].cpu().numpy(), [-1.0, 0.0, 0.0], [1.0, 1.0, 1.0]).astype(np.float32)
        return {"waypoints": driven_plan(o, dev), "controls": controls,
                "uncertainty": torch.sigmoid(o["uncertainty_logit"]).cpu().numpy()}

    source = {"checkpoint": agent.checkpoint,
              "checkpoint_sha256": sha256_of(Path(agent.checkpoint) / "model.safetensors")}
    return predict, source, agent.preset.encoder.lidar_input
