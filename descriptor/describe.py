"""Compiles a run's route logs into a task-1 corpus: every frame -> facts -> prompt and target -> a Parquet row."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import shutil
import sys
import tempfile
from pathlib import Path

from tqdm import tqdm

from promptdrive.collector.logformat import Frame
from promptdrive.collector.reader import LogError, RouteLog
from promptdrive.collector.sensors.lidar import LidarSpec, bev, decode_ranges, points_from_ranges
from promptdrive.datasets.format import (
    CARD_FILE, INFO_FILE, SPLITS, CorpusInfo, ShardWriter, card_text, split_of, write_atomic,
)

from .facts import Facts, facts_of
from .render import Rendered, Renderer

TASK_DRIVE = 1


def describe_run(run: Path, out: Path, templates: Path | None = None, test_towns: tuple[str, ...] = (),
                 quiet: bool = False, workers: int = 1) -> CorpusInfo:
    """Build the corpus of `run` into `out` (written beside it, then renamed into place).

    Logs are described in `workers` processes; their rows are written in log order, so the shards do not depend
    on the number of workers. A log that cannot be read is skipped whole and listed in info.json."""
    run, out = Path(run), Path(out)
    logs = sorted((run / "routes").glob("*.mcap"))
    renderer = Renderer(templates)  # fails early, here, on a bad template folder
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    writers = {s: ShardWriter(tmp, s) for s in SPLITS}
    info = CorpusInfo(test_towns=list(test_towns), source_run=str(run),
                      templates={n: {"id": t.id, "version": t.version, "sha256": t.sha256}
                                 for n, t in renderer.templates.items()})
    jobs = [(path, templates, test_towns) for path in logs]
    pool = mp.get_context("spawn").Pool(workers) if workers > 1 and len(logs) > 1 else None
    try:
        results = pool.imap(log_rows, jobs) if pool is not None else map(log_rows, jobs)
        for path, rows, problem, config_hash in tqdm(results, total=len(jobs), unit="log", desc="describe",
                                                     disable=quiet, file=sys.stderr):
            if rows is None:
                info.skipped_logs.append({"path": str(path), "problem": problem})
                continue
            info.source_config_hash = config_hash
            for row in rows:
                writers[row["split"]].add(row)
        for s, w in writers.items():
            info.shards += w.close()
            info.counts[s] = sum(sh["rows"] for sh in w.shards)
        info.task_counts = {str(TASK_DRIVE): sum(info.counts.values())}
        write_atomic(tmp / INFO_FILE, info.to_json())
        write_atomic(tmp / CARD_FILE, card_text(info, out.name))
        tmp.chmod(0o755)  # mkdtemp makes it private
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        for w in writers.values():
            w.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if pool is not None:
            pool.terminate()
    return info


_RENDERERS: dict = {}  # per process: template folder -> Renderer


def log_rows(job: tuple) -> tuple[Path, list[dict] | None, str, str]:
    """All corpus rows of one log, or None and the problem when the log cannot be read (worker entry)."""
    path, templates, test_towns = job
    renderer = _RENDERERS.get(templates)
    if renderer is None:
        renderer = _RENDERERS[templates] = Renderer(templates)
    spec = LidarSpec()
    try:
        log = RouteLog(path)
        rows = []
        for frame in log.frames():
            facts = facts_of(frame)
            rows.append(corpus_row(frame, facts, renderer.render(facts), spec, test_towns))
        return path, rows, "", log.metadata["config_hash"]
    except LogError as e:
        return path, None, e.problem, ""


def corpus_row(frame: Frame, facts: Facts, text: Rendered, spec: LidarSpec, test_towns: tuple[str, ...]) -> dict:
    e = frame.ego
    facts_col = {k: v for k, v in facts.to_dict().items() if k not in (
        "sample_id", "latitude", "longitude", "waypoints", "steer", "throttle", "brake", "target_speed")}
    lidar = bev_bytes = None
    if frame.range_cm is not None:
        lidar = frame.range_cm.astype("<u2").tobytes()
        bev_bytes = bev(points_from_ranges(spec, decode_ranges(frame.range_cm))).tobytes()
    return {
        "sample_id": facts.sample_id, "run": frame.run, "route": frame.route, "town": frame.town,
        "frame": frame.index, "split": split_of(frame.town, frame.route, test_towns), "task": TASK_DRIVE,
        "weather": frame.weather,
        "camera": {"bytes": frame.camera_jpeg, "path": None} if frame.camera_jpeg is not None else None,
        "lidar_range_cm": lidar, "lidar_bev": bev_bytes,
        "speed": e.speed, "accel": e.accel, "yaw_rate": e.yaw_rate, "x": e.x, "y": e.y, "yaw": e.yaw,
        "latitude": e.latitude, "longitude": e.longitude, "speed_limit": e.speed_limit, "target_speed": e.target_speed,
        "command": frame.plan.command_name, "far_target": frame.plan.far_target,
        "waypoints": [list(p) for p in frame.waypoints], "waypoints_valid": frame.waypoints_valid,
        "steer": e.steer, "throttle": e.throttle, "brake": e.brake, "facts": facts_col,
        "system": text.system, "prompt": text.prompt, "target": text.target,
        "template_ids": ",".join(text.template_ids[n] for n in ("system", "prompt", "target")),
        "template_hash": _combined_hash(text.template_hashes), "uncertainty": None,
    }


def _combined_hash(hashes: dict[str, str]) -> str:
    return hashlib.sha256(json.dumps(hashes, sort_keys=True).encode()).hexdigest()


def describe_frame(log_path: Path, index: int, templates: Path | None = None) -> tuple[Facts, Rendered]:
    """Facts and text of one frame of one log (for someone writing a template)."""
    for frame in RouteLog(log_path).frames():
        if frame.index == index:
            facts = facts_of(frame)
            return facts, Renderer(templates).render(facts)
    raise IndexError(f"{log_path}: no frame {index}")

