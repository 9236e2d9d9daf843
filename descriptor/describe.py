"""Compiles a run's route logs into a corpus: every frame -> facts -> prompt and target -> a Parquet row (task 1),
and with error data the task-2 and task-3 rows of its mined frames (descriptor/tasks.py).

A build works in `<out>.partial/` beside the corpus:

    parts/route-00003.arrow   the log's rows but the sensor columns (Arrow IPC, lz4), written by the process that
                              described the log
    parts/route-00003.json    what they were made from (log sha256, templates, format, code), written last
    corpus/                   the corpus being assembled, renamed to `<out>` when complete
    lock                      held while a build runs

Logs are described in worker processes, each writing its own part (temporary name, then renamed). The parent
streams the parts in log order into the shard writers, copying the camera and range image bytes from the log beside
them and making the BEV (a part with them would be ten times larger, and writing and reading it back would cost
more than that), so the shards do not depend on the number of workers and memory does not grow with the corpus.
An interrupted build (Ctrl-C, SIGKILL) leaves its finished parts; the same command then reuses those that still
match (same log bytes, templates, format and code) and describes the rest, and the shards come out byte-identical
to an uninterrupted build. A complete build removes the work folder.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib
import json
import os
import shutil
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from promptdrive.common.outputs import temporary_name, write_atomic
from promptdrive.common.hashing import sha256_of, uniform_of
from promptdrive.common.engine import map_jobs
from promptdrive.common.errors import BadValue, PromptDriveError
from promptdrive.collector.logformat import DAGGER_LABELS, Frame
from promptdrive.common import storage
from promptdrive.common.outputs import OutputKind, claim_output, keep_foreign_files
from promptdrive.collector.reader import LogError, RouteLog
from promptdrive.common.definitions import COMMAND_NAMES, N_WAYPOINTS, WAYPOINT_DT, StandingClock
from promptdrive.collector.sensors.codecs import (
    BevGrid, CalibrationError, CameraLayout, LidarSpec, bev_from_range_cm,
)
from promptdrive.datasets.mined import ErrorRule
from promptdrive.datasets.card import corpus_owns, write_card
from promptdrive.datasets.format import (
    CORPUS_FORMAT, CORPUS_VERSION, INFO_FILE, SCHEMA, SPLITS, CorpusInfo, ShardWriter, is_corpus, split_of,
)

from .facts import Facts, facts_of, is_cruising
from .render import Rendered, Renderer
from .instructions import MISLEAD_SHARE, episodes_in_force
from .tasks import TASK_DRIVE, ErrorData, MinedFrame, TaskMix

PART_VERSION = 1  # bump when the rows made from the same log, templates and code change meaning
PART_BATCH_ROWS = 64  # rows per record batch of a part: what a worker holds before writing
WORK_SUFFIX = ".partial"  # the work folder: <out>.partial/
_PART_COMPRESSION = "lz4"  # parts are scratch: fast to write and read back; the shards are zstd
# Modules whose source decides a row's content: a part made by other code is not reused.
_ROW_MODULES = ("descriptor.facts", "descriptor.render", "descriptor.codec", "descriptor.describe", "datasets.format",
                "descriptor.language", "descriptor.tasks", "descriptor.instructions", "datasets.mined",
                "collector.reader", "collector.logformat", "collector.sensors.codecs")
BEV_GRID = BevGrid()  # TransFuser's: the grid of lidar_bev, recorded in info.json


@dataclass
class Build:
    """What a build did: the corpus's info, and how many logs were described, reused from an interrupted build
    or skipped as unreadable."""

    info: CorpusInfo
    described: int = 0
    reused: int = 0
    skipped: int = 0
    frames: int = 0
    kept_files: list[str] = field(default_factory=list)  # the user's files in the old corpus, kept in the new


class BuildBusy(PromptDriveError):
    """Another pd-describe is building the same corpus."""


class MixedGeometry(PromptDriveError):
    """Logs recorded with different sensor calibrations: one corpus has one geometry."""


CORPUS = OutputKind("corpus", f"a corpus has an {INFO_FILE} whose format is {CORPUS_FORMAT}", is_corpus)
_WORK_ENTRIES = {"parts", "lock", "corpus", "old"}  # all that a build keeps in its work folder


@dataclass(frozen=True)
class Sampling:
    """What a build keeps of a run: the BEV column (made from the range image) and a seeded share of the
    repetitive cruising frames (facts.is_cruising), recorded in info.json and the card."""

    bev: bool = False
    cruise_keep: float = 1.0  # share kept, in (0, 1]; 1 keeps every frame
    cruise_seed: int = 0
    mix: TaskMix = TaskMix()  # the tasks built, and how error frames become task-2/3 rows (descriptor/tasks.py)
    errors: tuple[Path, ...] = ()  # pd-mine folders (--errors)
    rule: ErrorRule = ErrorRule()  # which mined frames are errors
    perturbed: str = "keep"  # recovery data's perturbed frames: keep (marked in their column) or drop
    instructions: bool = False  # instruction episodes in the prompts and targets (descriptor/instructions.py)
    instruction_seed: int = 0
    mislead_share: float = MISLEAD_SHARE

    def __post_init__(self) -> None:
        if not 0.0 <= self.mislead_share <= 1.0:
            raise BadValue(f"--mislead-share must be in [0, 1], got {self.mislead_share}")
        if not 0.0 < self.cruise_keep <= 1.0:
            raise BadValue(f"--cruise-keep must be in (0, 1], got {self.cruise_keep}")
        if self.perturbed not in ("keep", "drop"):
            raise BadValue(f"--perturbed {self.perturbed!r}: expected keep or drop")
        if self.mix.errors_needed and not self.errors:
            raise BadValue(f"--tasks {','.join(map(str, self.mix.tasks))}: tasks 2 and 3 are made of the base "
                           "model's error data; give --errors MINED (a pd-mine --out folder)")
        if self.errors and not self.mix.errors_needed:
            raise BadValue("--errors without tasks 2 or 3: add --tasks 1,2,3 (or 1,3)")

    def keeps(self, facts: Facts) -> bool:
        if self.cruise_keep >= 1.0 or not is_cruising(facts):
            return True
        return uniform_of("cruise", self.cruise_seed, facts.sample_id) < self.cruise_keep


def describe_run(run: Path, out: Path, templates: Path | None = None, test_towns: tuple[str, ...] = (),
                 quiet: bool = False, workers: int = 1, sampling: Sampling = Sampling()) -> CorpusInfo:
    """Build the corpus of `run` into `out` (see build_corpus); returns its info."""
    return build_corpus(run, out, templates, test_towns, quiet, workers, sampling).info


def build_corpus(run: Path, out: Path, templates: Path | None = None, test_towns: tuple[str, ...] = (),
                 quiet: bool = False, workers: int = 1, sampling: Sampling = Sampling(), engine: str = "pool",
                 ray_address: str | None = None) -> Build:
    """Build the corpus of `run` into `out`, resuming an interrupted build of the same `out` (module docstring).
    Logs are described by `workers` processes of `engine` (common/engine.py: the local pool or Ray tasks); the
    corpus does not depend on either.

    A log that cannot be read is skipped whole and listed in info.json. An `out` of s3://bucket/prefix is built in
    a local staging folder, then published there (descriptor/publish.py)."""
    if storage.is_remote(out):
        from .publish import claim_prefix, publish_corpus, staging_folder

        claim_prefix(str(out))  # a prefix of the user's is refused before anything is described
        staged = staging_folder(str(out))
        build = build_corpus(run, staged, templates, test_towns, quiet, workers, sampling, engine, ray_address)
        publish_corpus(staged, str(out), quiet)
        return build
    run = Path(os.path.abspath(run))  # workers elsewhere (Ray) read the same paths
    out = claim_output(out, CORPUS, {"run being described": run})
    work = work_dir(out)
    claim_output(work, WORK, {"run being described": run}, flag=f"--out {out}: the work folder")
    logs = run_logs(run)
    renderer = _RENDERERS[templates] = Renderer(templates)  # fails early, here, on a bad template folder
    if sampling.mix.errors_needed:
        renderer.require_tasks()
    errors = error_data(sampling)  # fails early on a folder that is not pd-mine's
    key = part_key(renderer, test_towns, sampling, errors)
    parts = work / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    with open(work / "lock", "w") as lock:  # the lock goes with the file's closing, or the process's end
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BuildBusy(f"{out}: another pd-describe is building it ({work} is locked)") from None
        try:
            build = _build(run, out, logs, renderer, templates, test_towns, key, work, quiet, workers, sampling,
                           engine, ray_address)
        except BaseException:
            if not any(parts.glob("*.json")):  # nothing finished to resume from: leave no litter
                shutil.rmtree(work, ignore_errors=True)
            raise
        shutil.rmtree(work, ignore_errors=True)  # complete: nothing to resume (removed while still locked)
    return build


def run_logs(run: Path) -> list[Path]:
    """The route logs of a pd-collect run (routes/) or of DAgger mining's evaluation (logs/). An evaluation's logs
    of another agent are refused: their controls and waypoints are the agent's, which a corpus would teach as the
    expert's."""
    if (run / "routes").is_dir():
        return sorted((run / "routes").glob("*.mcap"))
    logs = sorted((run / "logs").glob("*.mcap"))
    for path in logs:
        try:
            labels = RouteLog(path).labels
        except (LogError, ValueError):
            continue  # unreadable: describe_log skips it and says why
        if labels.get("kind") != DAGGER_LABELS:
            raise BadValue(f"{path}: an evaluation log whose labels are the agent's own driving, not the expert's; "
                           "only the logs of pd-mine --closed-loop (DAgger) describe into a corpus")
    return logs


def work_dir(out: Path) -> Path:
    """The folder where a build of `out` keeps its parts until the corpus is complete."""
    out = Path(os.path.abspath(out))
    return out.with_name(out.name + WORK_SUFFIX)


WORK = OutputKind("describe work folder", f"one holds only {', '.join(sorted(_WORK_ENTRIES))}",
                  lambda folder: {p.name for p in folder.iterdir()} <= _WORK_ENTRIES)


def _build(run, out, logs, renderer, templates, test_towns, key, work, quiet, workers, sampling, engine,
           ray_address) -> Build:
    errors = error_data(sampling)  # loaded once per process (build_corpus loaded it)
    calibration = run_calibration(run, logs)  # before any work: a run of two geometries is refused
    parts = work / "parts"
    for stale in parts.glob("*.tmp-*"):  # left by a killed worker
        stale.unlink()
    tmp, old = work / "corpus", work / "old"
    for leftover in (tmp, old):  # a killed build's half-assembled corpus, or the corpus it was replacing
        shutil.rmtree(leftover, ignore_errors=True)
    tmp.mkdir()
    writers = {s: ShardWriter(tmp, s) for s in SPLITS}
    info = CorpusInfo(test_towns=list(test_towns), source_run=str(run),
                      templates={n: {"id": t.id, "version": t.version, "sha256": t.sha256}
                                 for n, t in renderer.templates.items()},
                      bev=sampling.bev, cruise_keep=sampling.cruise_keep, cruise_seed=sampling.cruise_seed,
                      perturbed=sampling.perturbed,
                      sensors=calibration, bev_grid=asdict(BEV_GRID) if "lidar" in calibration else None,
                      commands={str(i): name for i, name in sorted(COMMAND_NAMES.items())},
                      waypoints={"count": N_WAYPOINTS, "dt": WAYPOINT_DT})
    if errors is not None:
        info.tasks = sampling.mix.to_dict()
        info.error_data = {"rule": errors.rule.to_dict(), "sources": errors.sources, "mined": errors.counts(),
                           "frames": 0, "error_frames": 0, "error_rows": 0, "keep_rows": 0}
    if sampling.instructions:
        renderer.require_instructions()
        info.instructions = {**instruction_settings(sampling), "episodes": {}, "rows": {}}
    task_rows = {str(t): 0 for t in sampling.mix.tasks}
    build = Build(info)
    jobs = [(path, parts / f"{path.stem}.arrow", key, templates, test_towns, sampling) for path in logs]
    bar = tqdm(total=len(jobs), unit="log", desc="describe", disable=quiet, file=sys.stderr)
    try:
        for part in map_jobs(describe_log, jobs, engine, workers, ray_address):
            if part["reused"]:
                build.reused += 1
            else:
                build.described += 1
            if part["problem"]:
                build.skipped += 1
                info.skipped_logs.append({"path": str(part["path"]), "problem": part["problem"]})
            else:
                info.source_config_hash = part["config_hash"]
                info.cruise_dropped += part["dropped"]
                info.perturbed_frames += part.get("perturbed", 0)
                for t, n in part["task_rows"].items():
                    task_rows[t] += n
                if info.instructions is not None:
                    for what in ("episodes", "rows"):
                        for kind, n in part["instructions"][what].items():
                            info.instructions[what][kind] = info.instructions[what].get(kind, 0) + n
                if info.error_data is not None:
                    for k in ("frames", "error_frames", "error_rows", "keep_rows"):
                        info.error_data[k] += part["error_counts"][k]
                for batch in full_batches(part, sampling.bev):
                    writers[part["split"]].add_batch(batch)
                build.frames += part["rows"]
            bar.set_postfix_str(f"{build.frames} frames, {build.reused} logs reused", refresh=False)
            bar.update()
        bar.close()
        for s, w in writers.items():
            info.shards += w.close()
            info.counts[s] = sum(sh["rows"] for sh in w.shards)
        info.task_counts = task_rows
        if info.error_data is not None and info.error_data["frames"] == 0 and build.frames:
            raise BadValue(f"--errors {', '.join(str(p) for p in sampling.errors)}: none of its sample ids is a frame "
                           f"of {run} (mined from another run?)")
        write_atomic(tmp / INFO_FILE, info.to_json())
        write_card(tmp, info, out.name)  # its statistics and plots read back from the closed shards
        if out.exists():
            build.kept_files = keep_foreign_files(out, tmp, corpus_owns)
            out.rename(old)  # out is never half old, half new
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        bar.close()
        for w in writers.values():
            w.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return build



def run_calibration(run: Path, logs: list[Path]) -> dict:
    """The sensor calibration the logs record (their promptdrive.sensors record), the same for every log that has
    sensors; {} when none has. MixedGeometry, naming the logs, when they differ; a calibration the codecs cannot
    decode is refused naming its log. Unreadable logs are left to describe_log (skipped and listed)."""
    groups: dict[str, list[Path]] = {}
    for path in logs:
        try:
            calibration = RouteLog(path).sensors
        except LogError:
            continue
        if calibration:
            groups.setdefault(json.dumps(calibration, sort_keys=True), []).append(path)
    kinds = [(json.loads(key), paths) for key, paths in groups.items()]
    if len(kinds) > 1:
        first = kinds[0][0]
        parts = [f"{_names(paths)} {'record' if len(paths) > 1 else 'records'} "
                 + ("one" if k == 0 else f"another (differing in {', '.join(_differences(first, c))})")
                 for k, (c, paths) in enumerate(kinds)]
        raise MixedGeometry(f"{run}: the logs record {len(kinds)} different sensor calibrations, and one corpus has "
                            f"one geometry: {'; '.join(parts)}. Describe each set of logs into its own corpus")
    if not kinds:
        return {}
    calibration, paths = kinds[0]
    try:
        if "lidar" in calibration:
            LidarSpec.from_calibration(calibration["lidar"])
        if "camera" in calibration:
            CameraLayout.from_calibration(calibration["camera"])
    except CalibrationError as e:
        raise MixedGeometry(f"{paths[0]}: {e}") from None
    return calibration


def _names(paths: list[Path], most: int = 4) -> str:
    names = [p.name for p in paths[:most]]
    return ", ".join(names) + (f" and {len(paths) - most} more" if len(paths) > most else "")


def _differences(a: dict, b: dict) -> list[str]:
    """The keys (sensor.key) whose values differ between two calibrations."""
    out = []
    for sensor in sorted(set(a) | set(b)):
        x, y = a.get(sensor), b.get(sensor)
        if not isinstance(x, dict) or not isinstance(y, dict):
            out += [sensor] if x != y else []
            continue
        out += [f"{sensor}.{k}" for k in sorted(set(x) | set(y)) if x.get(k) != y.get(k)]
    return out


# --- parts: one log's rows ---------------------------------------------------------------------------------------
_CODE_HASH: list[str] = []


def part_key(renderer: Renderer, test_towns: tuple[str, ...], sampling: Sampling = Sampling(),
             errors: ErrorData | None = None) -> dict:
    """What a part's rows depend on besides its log: a part made under another key is described again."""
    if not _CODE_HASH:
        h = hashlib.sha256()
        for name in _ROW_MODULES:
            h.update(name.encode() + b"\0" + Path(importlib.import_module(f"promptdrive.{name}").__file__).read_bytes())
        _CODE_HASH.append(h.hexdigest())
    return {"part_version": PART_VERSION, "corpus_version": CORPUS_VERSION,
            "schema": hashlib.sha256(PART_SCHEMA.serialize().to_pybytes()).hexdigest(),
            "template_hash": _combined_hash({n: t.sha256 for n, t in renderer.templates.items()}),
            "test_towns": sorted(test_towns), "code": _CODE_HASH[0],
            "cruise_keep": sampling.cruise_keep, "cruise_seed": sampling.cruise_seed, "perturbed": sampling.perturbed,
            "tasks": sampling.mix.to_dict(), "errors": errors.content_hash() if errors is not None else None,
            "instructions": instruction_settings(sampling)}


def instruction_settings(sampling: Sampling) -> dict | None:
    """What the instruction episodes depend on besides the log (None without --instructions)."""
    return {"seed": sampling.instruction_seed, "mislead_share": sampling.mislead_share} \
        if sampling.instructions else None


_RENDERERS: dict = {}  # per process: template folder -> Renderer
_ERRORS: dict = {}  # per process: (mined folders, rule) -> ErrorData


def error_data(sampling: Sampling) -> ErrorData | None:
    """The build's error data (loaded once per process), None without --errors."""
    if not sampling.errors:
        return None
    key = (sampling.errors, sampling.rule)
    if key not in _ERRORS:
        _ERRORS.clear()  # one build's at a time
        _ERRORS[key] = ErrorData(list(sampling.errors), sampling.rule)
    return _ERRORS[key]


def describe_log(job: tuple) -> dict:
    """Write the part of one log, or find it already written under the same key (worker entry).

    Returns the part's record: path, part, reused, split, rows, config_hash and problem ("" when the log was
    read; otherwise it was skipped and the part holds no rows)."""
    path, part, key, templates, test_towns, sampling = job
    record_path = part.with_suffix(".json")
    log_sha = sha256_of(path)
    try:
        record = json.loads(record_path.read_text())
        if record["key"] == key and record["log_sha256"] == log_sha and (
                record["problem"] or part.stat().st_size == record["bytes"]):
            return {**record, "path": path, "part": part, "reused": True}
    except (OSError, ValueError, KeyError):
        pass  # no part yet, or an unfinished one
    record_path.unlink(missing_ok=True)
    renderer = _RENDERERS.get(templates)
    if renderer is None:
        renderer = _RENDERERS[templates] = Renderer(templates)
    errors = error_data(sampling)
    record = {"key": key, "log": path.name, "log_sha256": log_sha, "split": "", "rows": 0, "sensor_frames": 0,
              "dropped": 0, "perturbed": 0, "bytes": 0, "config_hash": "", "problem": "",
              "task_rows": {str(t): 0 for t in sampling.mix.tasks},
              "error_counts": {"frames": 0, "error_frames": 0, "error_rows": 0, "keep_rows": 0},
              "instructions": {"episodes": {}, "rows": {}}}
    tmp = temporary_name(part)
    try:
        log = RouteLog(path)
        m = log.metadata
        split = split_of(m["town"], int(m["route"]), test_towns)
        log_name = f"{path.parent.name}/{path.name}"  # relative to the run folder
        with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(
                sink, PART_SCHEMA, options=pa.ipc.IpcWriteOptions(compression=_PART_COMPRESSION)) as writer:
            rows = []
            in_force = episodes_in_force(log, renderer, sampling.instruction_seed, sampling.mislead_share,
                                         record["instructions"]) if sampling.instructions else {}
            clock = StandingClock()  # over every frame of the log, the ones not kept too
            for frame in log.frames(sensors=False):  # the parent copies them from the log (full_batches)
                facts = facts_of(frame)
                stood = clock.update(frame.time, frame.ego.speed)
                record["perturbed"] += frame.perturbed
                if frame.perturbed and sampling.perturbed == "drop":
                    continue
                if not sampling.keeps(facts):
                    record["dropped"] += 1
                    continue
                mined = errors.frame(facts.sample_id) if errors is not None else None
                said = in_force.get(frame.index)
                text = renderer.render(facts)
                if said is not None:
                    text = said.added_to(text)
                    counted = record["instructions"]["rows"]
                    counted[said.instruction.kind] = counted.get(said.instruction.kind, 0) + 1
                rows.append(corpus_row(frame, facts, text, split, log.has_sensors, mined=mined, log=log_name,
                                       said=said, stood=stood))
                record["task_rows"]["1"] += 1
                if mined is not None:
                    counts = record["error_counts"]
                    counts["frames"] += 1
                    counts["error_frames"] += mined.error
                    for task in sampling.mix.tasks_of(facts.sample_id, mined.error, mined.proposal.disagreement):
                        text = renderer.render_task(facts, task, mined.proposal, mined.fired)
                        rows.append(corpus_row(frame, facts, text, split, log.has_sensors, task, mined, log_name,
                                               stood=stood))
                        record["task_rows"][str(task)] += 1
                        counts["error_rows" if mined.error else "keep_rows"] += 1
                record["sensor_frames"] += log.has_sensors
                if len(rows) >= PART_BATCH_ROWS:
                    writer.write_batch(rows_to_batch(rows))
                    record["rows"] += len(rows)
                    rows = []
            if rows:
                writer.write_batch(rows_to_batch(rows))
                record["rows"] += len(rows)
        os.replace(tmp, part)
        record.update(split=split, bytes=part.stat().st_size, config_hash=m["config_hash"])
    except LogError as e:
        tmp.unlink(missing_ok=True)
        part.unlink(missing_ok=True)
        record.update(rows=0, problem=e.problem)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    write_atomic(record_path, json.dumps(record, indent=1, sort_keys=True) + "\n")  # the part counts from here
    return {**record, "path": path, "part": part, "reused": False}


def read_part(part: Path):
    """The record batches of a part, one at a time."""
    with pa.memory_map(str(part)) as source:
        reader = pa.ipc.open_file(source)
        for i in range(reader.num_record_batches):
            yield reader.get_batch(i)


def full_batches(record: dict, bev: bool = False):
    """The batches of a part (describe_log's record) with the sensor columns put in: the camera and the range
    image copied from the log, the BEV made from the range image when `bev`. Batches of SCHEMA, in row order."""
    log = RouteLog(record["path"])
    sensors = log.sensor_frames() if record["sensor_frames"] else iter(())
    # The range images' geometry: the one this log records.
    spec = LidarSpec.from_calibration(log.sensors["lidar"]) if "lidar" in log.sensors else None
    grid = asdict(BEV_GRID)

    last: list = [None, None, None]  # the sensor frame found last: a frame's task rows follow one another

    def sensors_at(log_time: int) -> tuple:
        """The sensor frame logged at `log_time`, passing those of frames left out (down-sampled)."""
        if last[0] == log_time:
            return last[1], last[2]
        for t, jpeg, range_cm in sensors:
            if t == log_time:
                last[:] = t, jpeg, range_cm
                return jpeg, range_cm
            if t > log_time:
                break
        raise LogError(record["path"], "fewer sensor frames than when it was described (changed since?)")

    for batch in read_part(record["part"]):
        frames = [sensors_at(t) if has else (None, None)
                  for has, t in zip(batch.column("has_sensors").to_pylist(), batch.column("log_time_ns").to_pylist())]
        cameras = [jpeg for jpeg, _ in frames]
        ranges = [range_cm for _, range_cm in frames]
        shapes = {r.shape for r in ranges if r is not None}
        if shapes and (spec is None or shapes != {(spec.beams, spec.azimuths)}):
            raise LogError(record["path"], f"range images of shape {sorted(shapes)}, its LiDAR calibration says "
                           f"{'none' if spec is None else (spec.beams, spec.azimuths)}")
        if shapes and all(r is not None for r in ranges):
            # The range images and the BEVs stacked into one buffer each, which the column takes as it is.
            lidar = _fixed_binary(np.stack(ranges).astype("<u2", copy=False))
            grids = (_fixed_binary(np.stack([bev_from_range_cm(spec, r, **grid) for r in ranges])) if bev
                     else pa.nulls(len(ranges), pa.binary()))
        else:
            lidar = _binary([None if r is None else r.astype("<u2").tobytes() for r in ranges])
            grids = _binary([None if r is None or not bev else bev_from_range_cm(spec, r, **grid).tobytes()
                             for r in ranges])
        sensor = {"camera": _image_struct(cameras, SCHEMA.field("camera").type), "lidar_range_cm": lidar,
                  "lidar_bev": grids}
        yield pa.RecordBatch.from_arrays([sensor[f.name] if f.name in sensor else batch.column(f.name)
                                          for f in SCHEMA], schema=SCHEMA)
    if record["dropped"] == 0 and next(sensors, None) is not None:
        raise LogError(record["path"], "more sensor frames than when it was described (changed since?)")


# --- rows --------------------------------------------------------------------------------------------------------
SENSOR_COLUMNS = ("camera", "lidar_range_cm", "lidar_bev")
# A part's schema: SCHEMA without the sensor columns, and whether the frame has sensor data in the log.
PART_SCHEMA = pa.schema([f for f in SCHEMA if f.name not in SENSOR_COLUMNS] + [("has_sensors", pa.bool_())])


def corpus_row(frame: Frame, facts: Facts, text: Rendered, split: str, has_sensors: bool, task: int = TASK_DRIVE,
               mined: MinedFrame | None = None, log: str = "", said=None, stood: float = 0.0) -> dict:
    """One row of a frame, by column name (PART_SCHEMA: the sensor columns come from the log, see full_batches):
    its task's text, the frame's error data when it was mined, and `stood` [s] the car had stood still."""
    e = frame.ego
    facts_col = dict(facts.__dict__)  # the struct takes the FACTS fields and leaves the rest
    facts_col["objects"] = [o.__dict__ for o in facts.objects]
    return {
        "sample_id": facts.sample_id, "run": frame.run, "route": frame.route, "town": frame.town,
        "frame": frame.index, "log_time_ns": frame.log_time_ns, "log": log, "split": split, "task": task,
        "weather": frame.weather, "perturbed": frame.perturbed,
        "has_sensors": has_sensors,
        "speed": e.speed, "accel": e.accel, "yaw_rate": e.yaw_rate, "x": e.x, "y": e.y, "yaw": e.yaw,
        "latitude": e.latitude, "longitude": e.longitude, "speed_limit": e.speed_limit, "target_speed": e.target_speed,
        "command": frame.plan.command_name, "far_target": frame.plan.far_target,
        "route_ahead": frame.plan.next_points,
        "waypoints": frame.waypoints, "waypoints_valid": frame.waypoints_valid,
        "steer": e.steer, "throttle": e.throttle, "brake": e.brake, "prev_steer": e.prev_steer,
        "prev_throttle": e.prev_throttle, "prev_brake": e.prev_brake, "facts": facts_col,
        "system": text.system, "prompt": text.prompt, "target": text.target,
        "template_ids": ",".join(text.template_ids.values()),  # system, prompt, target of its task
        "template_hash": _combined_hash(text.template_hashes),
        **(mined.columns() if mined is not None else _NOT_MINED),
        "instruction": said.column() if said is not None else None,
        "stood_s": stood,
    }


_NOT_MINED = {"error": None, "error_rule": None, "proposal": None, "deviations": None}


def rows_to_batch(rows: list[dict]) -> pa.RecordBatch:
    """Rows (corpus_row) as a record batch of PART_SCHEMA, built column by column."""
    return pa.RecordBatch.from_arrays([pa.array([r[f.name] for r in rows], f.type) for f in PART_SCHEMA],
                                      schema=PART_SCHEMA)


def _binary(values: list) -> pa.Array:
    """A binary array with one copy of the bytes (pa.array grows its buffer as it goes)."""
    if all(v is None for v in values):
        return pa.nulls(len(values), pa.binary())
    if any(v is None for v in values) or sum(len(v) for v in values) >= 2**31:
        return pa.array(values, pa.binary())
    offsets = np.zeros(len(values) + 1, np.int32)
    np.cumsum([len(v) for v in values], out=offsets[1:])
    data = pa.py_buffer(b"".join(values))
    return pa.Array.from_buffers(pa.binary(), len(values), [None, pa.py_buffer(offsets), data])


def _fixed_binary(rows: np.ndarray) -> pa.Array:
    """A binary array of the rows of a C-contiguous 2-D (or more) array, each row one value, without a copy."""
    n = len(rows)
    size = rows[0].nbytes if n else 0
    offsets = np.arange(0, (n + 1) * size, size, dtype=np.int32) if n else np.zeros(1, np.int32)
    data = pa.py_buffer(np.ascontiguousarray(rows))
    return pa.Array.from_buffers(pa.binary(), n, [None, pa.py_buffer(offsets), data])


def _image_struct(jpegs: list, type_: pa.DataType) -> pa.Array:
    """Hugging Face's Image struct: {bytes: the JPEG, path: null}; null where a frame has no camera."""
    if any(j is None for j in jpegs):
        return pa.array([None if j is None else {"bytes": j, "path": None} for j in jpegs], type_)
    return pa.StructArray.from_arrays([_binary(jpegs), pa.nulls(len(jpegs), pa.string())], fields=list(type_))


def _combined_hash(hashes: dict[str, str]) -> str:
    return hashlib.sha256(json.dumps(hashes, sort_keys=True).encode()).hexdigest()


def describe_frame(log_path: Path, index: int, templates: Path | None = None) -> tuple[Facts, Rendered]:
    """Facts and text of one frame of one log (for someone writing a template)."""
    for frame in RouteLog(log_path).frames():
        if frame.index == index:
            facts = facts_of(frame)
            return facts, Renderer(templates).render(facts)
    raise BadValue(f"{log_path}: no frame {index}")
