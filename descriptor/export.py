"""Exports of a corpus that other trainers read as they are (docs/exports.md):

    chat     TRL's conversational vision format: `messages` (system / user / assistant) and `images` (the camera),
             Parquet per corpus shard plus JSONL without the images
    llava    LLaVA's conversation JSON per split, the camera as JPEG files beside it
    lerobot  a LeRobot v3.0 dataset: one episode per route, state, action and the camera per frame

Every export checks the corpus's format version and shards first, records the corpus it came from in its
`export.json`, and is written in `<out>.tmp-<pid>/` and renamed to `<out>` when complete, so `<out>` is never half
written. It lives in descriptor/ because it needs the prompt's placeholder (render.MM_TOKENS) and the output
claim (common/outputs.py).
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from promptdrive.collector import __version__
from promptdrive.common.errors import BadValue, PromptDriveError
from promptdrive.common.outputs import (
    OutputKind, OutputRefused, claim_output, files_under, foreign_note, keep_foreign_files, process_running,
    read_json_object,
)
from promptdrive.datasets.format import INFO_FILE, SPLITS, CorpusInfo, open_corpus, verify_shards

from .render import COMMAND_TEXT, MM_TOKENS

EXPORT_FORMAT = "promptdrive-export"  # export.json's "format": what marks a folder as an export
EXPORT_VERSION = "1.0"
EXPORT_FILE = "export.json"
KINDS = ("chat", "llava", "lerobot")
LLAVA_IMAGE_TOKEN = "<image>"
BATCH_ROWS = 256  # rows read from a shard at a time: memory holds a batch and what it becomes


class ExportError(PromptDriveError):
    """A corpus that an export cannot represent as it is; the message names the sample or route (export() puts
    the corpus before it)."""


def is_export(folder: Path, kind: str) -> bool:
    info = read_json_object(Path(folder) / EXPORT_FILE)
    return info is not None and info.get("format") == EXPORT_FORMAT and info.get("kind") == kind


def output_kind(kind: str) -> OutputKind:
    return OutputKind(f"{kind} export", f"one holds the {EXPORT_FILE} of pd-export {kind}",
                      lambda folder: is_export(folder, kind))


TEMPORARY_MARK = ".pd-export-temporary"  # in an export's temporary folder, with its pid, until it is renamed


def export(kind: str, corpus: str | Path, out: str | Path, quiet: bool = False, **options) -> dict:
    """Write the `kind` export of `corpus` into `out` (claimed first: new, empty or an export of the same kind);
    returns what its export.json holds. `options` go to the kind's writer (lerobot: data_file_bytes)."""
    if kind not in KINDS:
        raise BadValue(f"export kind {kind!r} is unknown: expected one of {', '.join(KINDS)}")
    corpus = Path(corpus)
    info = open_corpus(corpus)
    out = claim_output(out, output_kind(kind), {"corpus": corpus}, flag="OUT")
    verify_shards(corpus, info)
    _remove_stale_temporaries(out)
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    if (tmp / TEMPORARY_MARK).is_file():  # this process's own, from an export it started before
        shutil.rmtree(tmp)
    if tmp.exists() or tmp.is_symlink():
        raise OutputRefused(f"OUT {out}: {tmp} exists and is not an export's temporary folder (no "
                            f"{TEMPORARY_MARK}); it is left as it is: move it or choose another OUT")
    tmp.mkdir()
    (tmp / TEMPORARY_MARK).write_text(f"{os.getpid()}\n")
    total = sum(info.counts.get(s, 0) for s in SPLITS)
    bar = tqdm(total=total, unit="row", desc=f"export {kind}", disable=quiet, file=sys.stderr)
    try:
        written = _WRITERS[kind](corpus, info, tmp, bar, **options)
        bar.close()
        # What a rebuild in place may replace; anything else is kept.
        contents = [name for name in files_under(tmp) if name != TEMPORARY_MARK]
        meta = {"format": EXPORT_FORMAT, "kind": kind, "version": EXPORT_VERSION, "promptdrive": __version__,
                "corpus": _corpus_record(corpus, info), **written, "contents": contents}
        (tmp / EXPORT_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
        kept = keep_foreign_files(out, tmp, _owned_by_export(out, tmp), flag="OUT") if out.is_dir() else []
        (tmp / TEMPORARY_MARK).unlink()
        _replace(tmp, out)
        if kept:
            print(f"pd-export: {foreign_note(out, kept)}", file=sys.stderr)
    except BaseException as e:
        bar.close()
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, ExportError):
            raise ExportError(f"CORPUS {corpus}: {e}") from None
        raise
    return meta


def _corpus_record(corpus: Path, info: CorpusInfo) -> dict:
    """What identifies the corpus: its info.json (which lists every shard's sha256) by hash, and where it was."""
    return {"path": str(corpus.resolve()), "version": info.version,
            "info_sha256": hashlib.sha256((corpus / INFO_FILE).read_bytes()).hexdigest(),
            "source_run": info.source_run, "source_config_hash": info.source_config_hash, "counts": info.counts,
            "templates": info.templates}


def _owned_by_export(old: Path, new: Path):
    """Which files of the export at `old` an export wrote: its export.json's `contents`; for one from before it
    was recorded, those under the top-level names the new export writes."""
    recorded = (read_json_object(old / EXPORT_FILE) or {}).get("contents")
    if isinstance(recorded, list):
        ours = {EXPORT_FILE, *recorded}
        return lambda name: name in ours
    tops = {p.name for p in new.iterdir()}
    return lambda name: name.split("/", 1)[0] in tops


def _replace(tmp: Path, out: Path) -> None:
    """Put the complete `tmp` at `out`; a previous export there is moved aside first and removed after."""
    old = out.with_name(f"{out.name}.old-{os.getpid()}")
    if out.exists():
        out.rename(old)
    tmp.rename(out)
    shutil.rmtree(old, ignore_errors=True)


def _remove_stale_temporaries(out: Path) -> None:
    """Remove the temporary folders of exports to `out` that were killed (their process is gone): only those that
    hold the mark an export writes into its temporary folder, never a folder by its name alone."""
    for path in out.parent.glob(f"{glob.escape(out.name)}.tmp-*"):
        pid = path.name.rsplit("-", 1)[-1]
        mark = path / TEMPORARY_MARK
        if (pid.isdigit() and not path.is_symlink() and mark.is_file() and mark.read_text().strip() == pid
                and not process_running(int(pid))):
            shutil.rmtree(path, ignore_errors=True)


def _rows(corpus: Path, info: CorpusInfo, split: str, columns: list[str]) -> Iterator[tuple[int, list[dict]]]:
    """(shard number, rows) of `split`'s shards in info.json's order, a batch at a time."""
    for number, shard in enumerate(s for s in info.shards if s["split"] == split):
        for batch in pq.ParquetFile(corpus / shard["path"]).iter_batches(batch_size=BATCH_ROWS, columns=columns):
            yield number, batch.to_pylist()


def _splits(info: CorpusInfo) -> list[str]:
    return [s for s in SPLITS if info.counts.get(s)]


def prompt_parts(prompt: str, sample_id: str) -> tuple[str, str]:
    """The prompt's text before and after its one multi-modal placeholder (where the camera image goes)."""
    parts = prompt.split(MM_TOKENS)
    if len(parts) != 2:
        raise ExportError(f"sample {sample_id}: its prompt holds {len(parts) - 1} {MM_TOKENS} placeholders; an "
                          "export puts the camera image at exactly one (pd-describe --lint checks the templates)")
    return parts[0], parts[1]


def _camera_bytes(row: dict) -> bytes:
    camera = row["camera"]
    if camera is None or not camera["bytes"]:
        raise ExportError(f"sample {row['sample_id']}: no camera image (a run collected with --sensors lidar or "
                          "none?); the exports need the camera")
    return camera["bytes"]


# --- chat: TRL's conversational vision format --------------------------------------------------------------------

_CONTENT = pa.list_(pa.struct([("type", pa.string()), ("text", pa.string())]))
_IMAGE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
_CHAT_FEATURES = {
    "sample_id": {"dtype": "string", "_type": "Value"},
    "messages": {"feature": {"role": {"dtype": "string", "_type": "Value"},
                             "content": {"feature": {"type": {"dtype": "string", "_type": "Value"},
                                                     "text": {"dtype": "string", "_type": "Value"}},
                                         "_type": "List"}},
                 "_type": "List"},
    "images": {"feature": {"_type": "Image"}, "_type": "List"},  # decodes as a list of PIL images
}
CHAT_SCHEMA = pa.schema([
    ("sample_id", pa.string()),
    ("messages", pa.list_(pa.struct([("role", pa.string()), ("content", _CONTENT)]))),
    ("images", pa.list_(_IMAGE)),
]).with_metadata({b"huggingface": json.dumps({"info": {"features": _CHAT_FEATURES}}).encode()})
_CHAT_COLUMNS = ["sample_id", "system", "prompt", "target", "camera"]


def chat_messages(row: dict) -> list[dict]:
    """System, user and assistant turns of a row, each a content list; the prompt's placeholder becomes the
    {"type": "image"} item and the text around it is kept as it is, so joining the user's texts with the
    placeholder where the image is gives the corpus's prompt back."""
    before, after = prompt_parts(row["prompt"], row["sample_id"])
    user = ([_text(before)] if before else []) + [{"type": "image", "text": None}] + ([_text(after)] if after else [])
    return [{"role": "system", "content": [_text(row["system"])]}, {"role": "user", "content": user},
            {"role": "assistant", "content": [_text(row["target"])]}]


def _text(text: str) -> dict:
    return {"type": "text", "text": text}


def _write_chat(corpus: Path, info: CorpusInfo, out: Path, bar: tqdm) -> dict:
    (out / "data").mkdir()
    (out / "jsonl").mkdir()
    files, counts = [], {}
    for split in _splits(info):
        writer, current = None, None  # one Parquet file per corpus shard, named as the shard
        with open(out / "jsonl" / f"{split}.jsonl", "w") as jsonl:
            for number, rows in _rows(corpus, info, split, _CHAT_COLUMNS):
                if number != current:
                    if writer is not None:
                        writer.close()
                    path, current = f"data/{split}-{number:05d}.parquet", number
                    writer = pq.ParquetWriter(out / path, CHAT_SCHEMA, compression="zstd")
                    files.append({"path": path, "split": split, "rows": 0})
                messages = [chat_messages(r) for r in rows]
                writer.write_table(pa.Table.from_pydict({
                    "sample_id": [r["sample_id"] for r in rows], "messages": messages,
                    "images": [[{"bytes": _camera_bytes(r), "path": None}] for r in rows]}, schema=CHAT_SCHEMA))
                files[-1]["rows"] += len(rows)
                for row, turns in zip(rows, messages):
                    jsonl.write(json.dumps({"sample_id": row["sample_id"], "messages": _without_nulls(turns)}) + "\n")
                counts[split] = counts.get(split, 0) + len(rows)
                bar.update(len(rows))
        writer.close()
        files.append({"path": f"jsonl/{split}.jsonl", "split": split, "rows": counts[split]})
    (out / "README.md").write_text(_chat_card(corpus, info, counts))
    return {"counts": counts, "files": files,
            "mapping": {MM_TOKENS: '{"type": "image"} in the user turn; the camera is images[0]'},
            "jsonl_images": "left out: join on sample_id with the Parquet files or the corpus"}


def _without_nulls(turns: list[dict]) -> list[dict]:
    """JSON's form of the turns: an image item is {"type": "image"}, without the null text Arrow needs."""
    return [{"role": t["role"], "content": [{k: v for k, v in c.items() if v is not None} for c in t["content"]]}
            for t in turns]


def _chat_card(corpus: Path, info: CorpusInfo, counts: dict) -> str:
    lines = ["---", "license: apache-2.0", "task_categories:", "- image-text-to-text", "tags:",
             "- autonomous-driving", "- trl", "configs:", "- config_name: default", "  data_files:"]
    for split in counts:
        lines += [f"  - split: {split}", f"    path: data/{split}-*.parquet"]
    lines += ["---", "", f"# {corpus.name}: chat export", "",
              f"TRL's conversational vision format of the PromptDrive corpus `{corpus.name}` (format {info.version}; "
              f"source run `{info.source_run}`), written by `pd-export chat`. `messages`: system, user (the camera "
              "as an image item where the prompt's multi-modal placeholder was, then the prompt's text) and "
              "assistant (the target); `images`: the camera JPEG. `jsonl/` holds the messages without the images.",
              "", "- rows: " + ", ".join(f"{s} {n}" for s, n in counts.items()), "", "```python",
              "from datasets import load_dataset",
              "load_dataset('parquet', data_files={'train': 'data/train-*.parquet'})", "```", ""]
    return "\n".join(lines)


# --- llava: LLaVA / ShareGPT conversation JSON -------------------------------------------------------------------

_SAFE_PART = re.compile(r"^[A-Za-z0-9_.-]+$")


def llava_record(row: dict, image: str) -> dict:
    """A LLaVA conversation: the prompt's placeholder becomes `<image>` in the human turn, the target is the gpt
    turn; the system text, which LLaVA's turns have no place for, is a key of its own."""
    if LLAVA_IMAGE_TOKEN in row["prompt"]:
        raise ExportError(f"sample {row['sample_id']}: its prompt already holds {LLAVA_IMAGE_TOKEN}, which LLaVA "
                          "reads as the image")
    before, after = prompt_parts(row["prompt"], row["sample_id"])
    return {"id": _sample_key(row), "image": image, "system": row["system"],
            "conversations": [{"from": "human", "value": before + LLAVA_IMAGE_TOKEN + after},
                              {"from": "gpt", "value": row["target"]}]}


def _sample_key(row: dict) -> str:
    """A row's id: its sample id, and its task where that is not driving (task 1), as re-query rows share the
    frame's sample id."""
    return row["sample_id"] if row.get("task", 1) == 1 else f"{row['sample_id']}/task-{row['task']}"


def _image_path(sample_id: str) -> str:
    """images/<run>/<route>/<frame>.jpg: the sample id's parts as folders, checked to stay inside the export."""
    parts = sample_id.split("/")
    if not all(_SAFE_PART.match(p) and p not in (".", "..") for p in parts):
        raise ExportError(f"sample {sample_id}: its id is not a path of plain names (run/route/frame)")
    return "images/" + "/".join(parts) + ".jpg"


def _write_llava(corpus: Path, info: CorpusInfo, out: Path, bar: tqdm) -> dict:
    counts, files = {}, []
    for split in _splits(info):
        path = f"{split}.json"
        with open(out / path, "w") as f:
            f.write("[")
            first = True
            for _, rows in _rows(corpus, info, split, _CHAT_COLUMNS + ["task"]):
                for row in rows:
                    image = _image_path(row["sample_id"])
                    record = llava_record(row, image)
                    target = out / image
                    if not target.exists():  # a re-query row shares its frame's image
                        target.parent.mkdir(parents=True, exist_ok=True)
                        target.write_bytes(_camera_bytes(row))
                    f.write(("\n" if first else ",\n") + json.dumps(record))
                    first = False
                counts[split] = counts.get(split, 0) + len(rows)
                bar.update(len(rows))
            f.write("\n]\n")
        files.append({"path": path, "split": split, "rows": counts[split]})
    return {"counts": counts, "files": files, "mapping": {MM_TOKENS: LLAVA_IMAGE_TOKEN},
            "image_folder": "the export's folder: `image` paths are relative to it"}


# --- lerobot: a LeRobot v3.0 dataset -----------------------------------------------------------------------------

LEROBOT_VERSION = "v3.0"
LEROBOT_CHUNK_FILES = 1000  # files per chunk folder (LeRobot's chunks_size)
LEROBOT_DATA_FILE_MB = 100  # a data file is closed after the episode that takes it past this (LeRobot's default)
LEROBOT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
LEROBOT_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
LEROBOT_TASKS_PATH = "meta/tasks.parquet"
CAMERA_KEY = "observation.images.camera"  # the three roof cameras side by side, as the corpus's camera column
STATE_NAMES = ("speed", "prev_steer", "prev_throttle", "prev_brake", "target_x", "target_y")
ACTION_NAMES = ("steer", "throttle", "brake")
_LEROBOT_COLUMNS = ["sample_id", "run", "route", "town", "frame", "log_time_ns", "task", "command", "camera",
                    *STATE_NAMES[:4], "facts.target_x", "facts.target_y", *ACTION_NAMES]
_INDEX_FEATURES = ("frame_index", "episode_index", "index", "task_index")
_TIME_TOLERANCE_NS = 100_000  # LeRobot's tolerance on timestamps (1e-4 s)


def lerobot_features(image_shape: tuple[int, int, int]) -> dict:
    """meta/info.json's features: dtype, shape and names of every data column."""
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}
    return {CAMERA_KEY: {"dtype": "image", "shape": list(image_shape), "names": ["height", "width", "channels"]},
            "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)},
            "action": {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": list(ACTION_NAMES)},
            "timestamp": scalar("float32"), **{k: scalar("int64") for k in _INDEX_FEATURES}}


def _lerobot_data_schema() -> pa.Schema:
    vector = lambda n: pa.list_(pa.float32(), n)
    value = lambda dtype: {"dtype": dtype, "_type": "Value"}
    hf = {CAMERA_KEY: {"_type": "Image"},
          "observation.state": {"feature": value("float32"), "length": len(STATE_NAMES), "_type": "List"},
          "action": {"feature": value("float32"), "length": len(ACTION_NAMES), "_type": "List"},
          "timestamp": value("float32"), **{k: value("int64") for k in _INDEX_FEATURES}}
    return pa.schema([(CAMERA_KEY, _IMAGE), ("observation.state", vector(len(STATE_NAMES))),
                      ("action", vector(len(ACTION_NAMES))), ("timestamp", pa.float32()),
                      *[(k, pa.int64()) for k in _INDEX_FEATURES]],
                     metadata={b"huggingface": json.dumps({"info": {"features": hf}}).encode()})


class _Moments:
    """Count, sum, sum of squares, min and max per dimension: LeRobot's stats (min, max, mean, std, count) of a
    feature, for an episode and, added up, for the dataset."""

    def __init__(self, dim: int):
        self.values, self.items = 0, 0
        self.sum, self.sumsq = np.zeros(dim), np.zeros(dim)
        self.min, self.max = np.full(dim, np.inf), np.full(dim, -np.inf)

    def add(self, x: np.ndarray, items: int) -> None:
        x = np.asarray(x, np.float64)
        self.values += len(x)
        self.items += items
        self.sum += x.sum(0)
        self.sumsq += (x * x).sum(0)
        self.min, self.max = np.minimum(self.min, x.min(0)), np.maximum(self.max, x.max(0))

    def merge(self, other: "_Moments") -> None:
        self.values += other.values
        self.items += other.items
        self.sum += other.sum
        self.sumsq += other.sumsq
        self.min, self.max = np.minimum(self.min, other.min), np.maximum(self.max, other.max)

    def stats(self, image: bool = False) -> dict:
        mean = self.sum / self.values
        std = np.sqrt(np.maximum(self.sumsq / self.values - mean * mean, 0.0))
        shape = (-1, 1, 1) if image else (-1,)  # an image's per channel, (3, 1, 1) as LeRobot keeps them
        out = {k: v.reshape(shape).tolist() for k, v in (("min", self.min), ("max", self.max), ("mean", mean),
                                                          ("std", std))}
        out["count"] = [self.items]
        return out


class _LeRobotWriter:
    """Episodes in, data files out: rolls to the next file after the episode that takes one past its size."""

    def __init__(self, out: Path, data_file_bytes: int):
        self.out, self.data_file_bytes = out, data_file_bytes
        self.schema = _lerobot_data_schema()
        self.file_index, self.writer, self.path = 0, None, None
        self.frames, self.fps, self.image_shape = 0, None, None
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.sources: list[dict] = []
        self.moments: dict[str, _Moments] = {}

    def add(self, rows: list[dict], split: str) -> None:
        first = rows[0]
        where = f"route {first['route']} of run {first['run']}"
        frames = [r["frame"] for r in rows]
        if frames != list(range(frames[0], frames[0] + len(frames))):
            raise ExportError(f"{where} has {len(frames)} of frames {frames[0]}..{frames[-1]}: a LeRobot episode "
                              "needs every frame at its fps; export a corpus built with --cruise-keep 1")
        self._check_times(np.diff([r["log_time_ns"] for r in rows]), where)
        n = len(rows)
        images = [_camera_bytes(r) for r in rows]
        tasks = [COMMAND_TEXT.get(r["command"], r["command"]) for r in rows]
        frame_index = np.arange(n, dtype=np.int64)
        episode_index = len(self.episodes)
        numeric = {
            "observation.state": np.array([[r[k] for k in STATE_NAMES[:4]] + [r["facts"]["target_x"],
                                           r["facts"]["target_y"]] for r in rows], np.float32),
            "action": np.array([[r[k] for k in ACTION_NAMES] for r in rows], np.float32),
            "timestamp": (frame_index / self.fps if self.fps else np.zeros(n)).astype(np.float32),
            "frame_index": frame_index, "episode_index": np.full(n, episode_index, np.int64),
            "index": self.frames + frame_index,
            "task_index": np.array([self.tasks.setdefault(t, len(self.tasks)) for t in tasks], np.int64)}
        columns = {CAMERA_KEY: pa.array([{"bytes": b, "path": None} for b in images], _IMAGE),
                   **{k: pa.FixedSizeListArray.from_arrays(v.ravel(), v.shape[1]) if v.ndim == 2 else pa.array(v)
                      for k, v in numeric.items()}}
        if self.writer is None:
            self.path = LEROBOT_DATA_PATH.format(chunk_index=self.file_index // LEROBOT_CHUNK_FILES,
                                                 file_index=self.file_index % LEROBOT_CHUNK_FILES)
            (self.out / self.path).parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.out / self.path, self.schema, compression="zstd")
        self.writer.write_table(pa.Table.from_pydict(columns, schema=self.schema))
        moments = {CAMERA_KEY: self._image_moments(images, where)}
        for key, values in numeric.items():
            values = values.reshape(n, -1)
            moments[key] = _Moments(values.shape[1])
            moments[key].add(values, n)
        record = {"episode_index": episode_index, "tasks": list(dict.fromkeys(tasks)), "length": n,
                  "data/chunk_index": self.file_index // LEROBOT_CHUNK_FILES,
                  "data/file_index": self.file_index % LEROBOT_CHUNK_FILES,
                  "dataset_from_index": self.frames, "dataset_to_index": self.frames + n,
                  "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        for key, m in moments.items():
            for stat, value in m.stats(image=key == CAMERA_KEY).items():
                record[f"stats/{key}/{stat}"] = value
            self.moments.setdefault(key, _Moments(len(m.sum))).merge(m)
        self.episodes.append(record)
        self.sources.append({"episode_index": episode_index, "run": first["run"], "route": first["route"],
                             "town": first["town"], "split": split, "first_frame": frames[0],
                             "first_sample_id": first["sample_id"]})
        self.frames += n
        if (self.out / self.path).stat().st_size >= self.data_file_bytes:
            self._close_file()

    def _check_times(self, steps: np.ndarray, where: str) -> None:
        """Frames evenly spaced at a whole number of frames per second (LeRobot's fps is an integer)."""
        if not len(steps):
            return
        if self.fps is None:
            fps = 1e9 / steps[0]
            if steps[0] <= 0 or abs(fps - round(fps)) > 1e-6:
                raise ExportError(f"{where}: frames {steps[0] / 1e9:g} s apart, not a whole number of frames per "
                                  "second as LeRobot's fps must be")
            self.fps = int(round(fps))
        if np.any(np.abs(steps - 1e9 / self.fps) > _TIME_TOLERANCE_NS):
            raise ExportError(f"{where}: frames are not {1 / self.fps:g} s apart throughout (LeRobot's fps "
                              f"{self.fps})")

    def _image_moments(self, images: list[bytes], where: str) -> _Moments:
        """Per-channel stats of RGB in [0, 1], as LeRobot's image stats, from a histogram of the 8-bit values
        (exact, and far faster than the pixels as floats)."""
        histogram = np.zeros((3, 256), np.int64)
        for data in images:
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ExportError(f"{where}: a camera image is not a readable JPEG")
            if self.image_shape is None:
                self.image_shape = bgr.shape
            elif bgr.shape != self.image_shape:
                raise ExportError(f"{where}: camera images of {bgr.shape} and {self.image_shape}; LeRobot's image "
                                  "feature has one shape")
            for channel in range(3):
                histogram[2 - channel] += np.bincount(bgr[:, :, channel].ravel(), minlength=256)
        level = np.arange(256) / 255.0
        m = _Moments(3)
        m.values, m.items = int(histogram[0].sum()), len(images)
        m.sum, m.sumsq = histogram @ level, histogram @ (level * level)
        seen = histogram > 0
        m.min = np.array([level[row].min() for row in seen])
        m.max = np.array([level[row].max() for row in seen])
        return m

    def _close_file(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
            self.file_index += 1

    def close(self, splits: dict[str, str], skipped: int) -> dict:
        self._close_file()
        if self.fps is None:
            raise ExportError("every route has a single frame, so the frame rate (LeRobot's fps) cannot be told")
        meta = self.out / "meta"
        path = self.out / LEROBOT_EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), path)
        pq.write_table(_tasks_table(self.tasks), self.out / LEROBOT_TASKS_PATH)
        stats = {k: m.stats(image=k == CAMERA_KEY) for k, m in self.moments.items()}
        (meta / "stats.json").write_text(json.dumps(stats, indent=1) + "\n")
        info = {"codebase_version": LEROBOT_VERSION, "robot_type": "promptdrive_car",
                "total_episodes": len(self.episodes), "total_frames": self.frames, "total_tasks": len(self.tasks),
                "chunks_size": LEROBOT_CHUNK_FILES, "data_files_size_in_mb": max(1, self.data_file_bytes // 2**20),
                "video_files_size_in_mb": 200, "fps": self.fps, "splits": splits,
                "data_path": LEROBOT_DATA_PATH, "video_path": None, "features": lerobot_features(self.image_shape)}
        (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
        return {"counts": {"episodes": len(self.episodes), "frames": self.frames}, "skipped_rows": skipped,
                "episodes": self.sources, "fps": info["fps"],
                "camera": "stored as images (JPEG bytes) in the data files, not as video"}


def _tasks_table(tasks: dict[str, int]) -> pa.Table:
    """meta/tasks.parquet as pandas writes LeRobot's: the task text is the index (named "task"), task_index the
    column; the pandas metadata makes `pd.read_parquet` give that index back without pandas here."""
    pandas = {"index_columns": ["task"], "column_indexes": [],
              "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                           "numpy_type": "int64", "metadata": None},
                          {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                           "metadata": None}],
              "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    return pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()),
                     "task": pa.array(list(tasks), pa.string())}).replace_schema_metadata(
        {b"pandas": json.dumps(pandas).encode()})


def _write_lerobot(corpus: Path, info: CorpusInfo, out: Path, bar: tqdm,
                   data_file_bytes: int = LEROBOT_DATA_FILE_MB * 2**20) -> dict:
    writer = _LeRobotWriter(out, data_file_bytes)
    splits, skipped, seen = {}, 0, set()
    for split in _splits(info):
        start, episode = len(writer.episodes), []
        for _, rows in _rows(corpus, info, split, _LEROBOT_COLUMNS):
            for row in rows:
                if row["task"] != 1:  # re-query and correction rows repeat a frame: an episode holds each once
                    skipped += 1
                    continue
                key = (row["run"], row["route"])
                if episode and key != (episode[0]["run"], episode[0]["route"]):
                    writer.add(episode, split)
                    episode = []
                if not episode and key in seen:
                    raise ExportError(f"route {key[1]} of run {key[0]} is not in one piece in the "
                                      f"{split} shards (pd-describe writes a route's frames together)")
                seen.add(key)
                episode.append(row)
            bar.update(len(rows))
        if episode:
            writer.add(episode, split)
        if len(writer.episodes) > start:
            splits[split] = f"{start}:{len(writer.episodes)}"
    if not writer.episodes:
        raise ExportError("no driving frames (task 1) to export")
    return writer.close(splits, skipped)


_WRITERS = {"chat": _write_chat, "llava": _write_llava, "lerobot": _write_lerobot}
