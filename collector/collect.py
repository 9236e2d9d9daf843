"""A collection run: routes planned from the config, driven in worker processes (one simulator each) of a local pool
or of Ray (common/engine.py), resumable, with the run's index (`routes.parquet`) and the expert's scores at the
end."""

from __future__ import annotations

import hashlib
import json
import sys
import time
import traceback
from contextlib import closing
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from .config import CollectConfig, ConfigError, RouteSpec, plan_routes
from .index import RouteRow
from .infractions import INFRACTION_KINDS
from promptdrive.common.engine import map_jobs
from promptdrive.common.errors import PromptDriveError, disk_full
from .logformat import LOG_FORMAT_VERSION
from promptdrive.common.outputs import OutputKind, atomic_path, claim_output, read_json_object, write_json_atomic
from .towns import TOWNS

CONFIG_FILE = "config.json"
INDEX_FILE = "routes.parquet"
SUMMARY_FILE = "summary.json"
ROUTES_DIR = "routes"


def _is_run(folder: Path) -> bool:
    config = read_json_object(folder / CONFIG_FILE)
    return config is not None and {"simulator", "routes", "seed"} <= set(config)


RUN = OutputKind("run", f"a run holds the {CONFIG_FILE} of pd-collect", _is_run)

_backends: dict = {}  # per worker process: simulator name -> backend


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # workers are one per core already


def _run_one(args: tuple[RouteSpec, CollectConfig, str, str]) -> RouteRow:
    """Worker entry: drive one route; a crash becomes a failed row carrying the error."""
    from .backends.base import make_backend
    from .runner import run_route

    spec, config, run_name, out = args
    started = time.perf_counter()
    log_path = Path(out) / ROUTES_DIR / f"{spec.name}.mcap"
    try:
        backend = _backends.get(spec.simulator)
        if backend is None:
            backend = _backends[spec.simulator] = make_backend(spec.simulator)
        row = run_route(backend, spec, config, run_name, log_path)
        row.log_bytes, row.log_sha256 = log_path.stat().st_size, file_sha256(log_path)
        row.log_format_version = LOG_FORMAT_VERSION
    except OSError as e:
        if disk_full(e):
            raise  # a full disk stops the run (collect says so); it is not this route's crash
        row = _crash_row(spec, e, started)
    except Exception as e:  # noqa: BLE001 - any crash of one route is recorded and the run goes on
        row = _crash_row(spec, e, started)
    write_json_atomic(Path(out) / ROUTES_DIR / f"{spec.name}.json", row.columns())
    return row


def _lost_row(job: tuple[RouteSpec, CollectConfig, str, str], e: Exception) -> RouteRow:
    """The row of a route whose worker process died on every try (Ray): a crash, run again on the next rerun."""
    spec, _, _, out = job
    row = RouteRow.crashed(spec, f"{type(e).__name__}: its worker process died on every try", 0.0)
    write_json_atomic(Path(out) / ROUTES_DIR / f"{spec.name}.json", row.columns())
    return row


def _crash_row(spec: RouteSpec, e: Exception, started: float) -> RouteRow:
    return crash_row(spec, e, started, _backends)


def crash_row(spec: RouteSpec, e: Exception, started: float, backends: dict) -> RouteRow:
    """The index row of a route that crashed; its simulator (in `backends`, by simulator name) is closed and
    dropped, so the next route starts a fresh one."""
    stale = backends.pop(spec.simulator, None)
    if stale is not None:
        try:
            stale.close()
        except Exception:  # noqa: BLE001 - the simulator may be the thing that broke
            pass
    last = traceback.format_exception_only(type(e), e)[-1].strip()
    return RouteRow.crashed(spec, last, time.perf_counter() - started)


def check_output_folder(out: Path, config: CollectConfig) -> None:
    """An output folder holds one run: refuse one whose config.json differs from this config."""
    path = out / CONFIG_FILE
    if not path.exists():
        return
    try:
        existing = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not valid JSON ({e}); remove it or choose another --out") from e
    mine = config.to_dict()
    diff = sorted(k for k in set(existing) | set(mine) if existing.get(k) != mine.get(k))
    if diff:
        shown = ", ".join(f"{k}: {existing.get(k)!r} there, {mine.get(k)!r} here" for k in diff)
        raise ConfigError(f"--out {out} holds another run ({path}: {shown}); choose another --out or rerun with "
                          f"the same flags to resume")


MCAP_MAGIC = b"\x89MCAP0\r\n"  # an MCAP file starts and ends with it


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()  # a log is a few MB


def _finished(out: Path, spec: RouteSpec) -> tuple[RouteRow | None, str]:
    """(row, "") of a route done in an earlier run whose log is whole, or (None, why it is run again): no row, a
    row that is not one (unreadable, keys missing), a crash, a log of another format version, or a log that is
    missing or damaged (its size, its MCAP end magic or its sha256 differ from the row's)."""
    row_path = out / ROUTES_DIR / f"{spec.name}.json"
    if not row_path.exists():
        return None, ""
    columns = read_json_object(row_path)
    try:
        row = RouteRow.from_columns(columns) if columns is not None else None
    except KeyError:
        row = None
    if row is None:
        return None, f"{row_path.name} is not a complete index row"
    if row.simulation_crashed:
        return None, ""  # crashed: run again, as before
    if row.log_format_version != LOG_FORMAT_VERSION:
        return None, (f"its log has format version {row.log_format_version}, this collector writes "
                      f"{LOG_FORMAT_VERSION}")
    damage = log_damage(out / row.log, row.log, row.log_bytes, row.log_sha256, "the index row's")
    return (None, damage) if damage else (row, "")


def log_damage(log: Path, name: str, size: int | None, sha256: str | None, whose: str) -> str:
    """"" when a finished log is whole, else why not: missing, or its size, MCAP end magic or sha256 not those
    `whose` record holds (a size or hash of None is not checked). One check for every resume that keeps a log."""
    if not log.is_file():
        return f"{name} is missing"
    actual = log.stat().st_size
    if size is not None and actual != size:
        return f"{name} is damaged ({actual} bytes, {size} when written)"
    with open(log, "rb") as f:
        f.seek(max(0, actual - len(MCAP_MAGIC)))
        if f.read() != MCAP_MAGIC:
            return f"{name} is damaged (no MCAP end)"
    if sha256 is not None and file_sha256(log) != sha256:
        return f"{name} is damaged (its sha256 differs from {whose})"
    return ""


def collect(config: CollectConfig, out: Path, workers: int, quiet: bool = False, engine: str = "pool",
            ray_address: str | None = None) -> list[RouteRow]:
    """Run (or resume) a collection into `out`; returns the index rows, ordered by route. `engine`: "pool" (local
    worker processes) or "ray" (tasks on the cluster at `ray_address`, or on a local Ray of `workers` CPUs); the
    same config gives the same logs with either."""
    from .backends.base import make_backend

    out = claim_output(out, RUN)
    check_output_folder(out, config)
    (out / ROUTES_DIR).mkdir(parents=True, exist_ok=True)
    for stale in (out / ROUTES_DIR).glob("*.tmp-*"):
        stale.unlink()  # left by a run that was killed
    write_json_atomic(out / CONFIG_FILE, config.to_dict())
    run_name = out.name
    specs = plan_routes(config)
    rows = {}
    todo = []
    for spec in specs:
        done, why = _finished(out, spec)
        if done is None:
            todo.append(spec)
            if why and not quiet:
                print(f"{spec.name}: {why}; collecting it again", file=sys.stderr)
        else:
            rows[spec.index] = done
    # Towns are built once, here, before any worker needs them.
    for town in sorted({s.town for s in todo}):
        preparer = make_backend(TOWNS[town].backend)
        preparer.prepare(TOWNS[town])
        preparer.close()
    if not quiet and rows:
        print(f"resuming {out}: {len(rows)} of {len(specs)} routes already done", file=sys.stderr)

    bar = tqdm(total=len(specs), initial=len(rows), unit="route", desc="collect", disable=quiet, file=sys.stderr,
               dynamic_ncols=True)
    frames = sum(r.frames for r in rows.values())
    started = time.perf_counter()
    new_frames = 0
    jobs = [(s, config, run_name, str(out)) for s in todo]
    workers = max(1, min(workers, len(todo) or 1))
    try:
        # Rows carry their route, so they are taken as they finish; leaving the block stops the workers.
        with closing(map_jobs(_run_one, jobs, engine=engine, workers=workers, ray_address=ray_address,
                              initializer=_worker_init, ordered=False, on_lost=_lost_row)) as results:
            for row in results:
                rows[row.route] = row
                frames += row.frames
                new_frames += row.frames
                rate = new_frames / max(time.perf_counter() - started, 1e-9)
                bar.set_postfix_str(f"{frames} frames, {rate:.0f} frames/s, last {row.town} {row.status}")
                bar.update(1)
    except (KeyboardInterrupt, OSError) as e:
        for stale in (out / ROUTES_DIR).glob("*.tmp-*"):
            stale.unlink()
        bar.close()
        full = disk_full(e)
        if isinstance(e, OSError) and not full:
            raise
        try:
            write_index(out, [rows[k] for k in sorted(rows)])
        except OSError:
            pass  # no room for the index either: the rows of the finished routes are kept beside their logs
        if full:
            raise DiskFull(f"--out {out}: the disk is full ({e.strerror}); the {len(rows)} finished routes are kept "
                           "and no partial log is left: free some space and rerun the same command to resume") from None
        raise
    bar.close()
    for stale in (out / ROUTES_DIR).glob("*.tmp-*"):
        stale.unlink()  # left by a worker that died (Ray ran its route again)
    ordered = [rows[k] for k in sorted(rows)]
    write_index(out, ordered)
    return ordered


class DiskFull(PromptDriveError):
    """The output's disk filled up during a run."""


def write_index(out: Path, rows: list[RouteRow]) -> None:
    """`routes.parquet` (one row per route) and `summary.json` (the expert's scores), each written atomically."""
    if not rows:
        return
    table = pa.Table.from_pylist([r.columns() for r in rows])
    with atomic_path(out / INDEX_FILE) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    write_json_atomic(out / SUMMARY_FILE, summarise(rows))


def summarise(rows: list[RouteRow]) -> dict:
    """Mean DS / RC / IP and infractions per km, per town and over all routes that ran."""
    def block(rs: list[RouteRow]) -> dict:
        ran = [r for r in rs if not r.simulation_crashed]
        km = sum(r.driven_m for r in ran) / 1000.0
        out = {"routes": len(rs), "ok": sum(r.status == "ok" for r in rs), "crashed": len(rs) - len(ran),
               "frames": sum(r.frames for r in rs), "km": round(km, 3)}
        for key in ("driving_score", "route_completion", "infraction_penalty"):
            vals = [getattr(r, key) for r in ran]
            out[key] = round(float(np.mean(vals)), 3) if vals else None
            out[f"{key}_std"] = round(float(np.std(vals)), 3) if vals else None
        out["infractions_per_km"] = {k: round(sum(r.infractions[k] for r in ran) / km, 4) if km > 0 else 0.0
                                     for k in INFRACTION_KINDS}
        return out

    towns = sorted({r.town for r in rows})
    return {"all": block(rows), "towns": {t: block([r for r in rows if r.town == t]) for t in towns}}


def format_table(summary: dict) -> str:
    """The expert's scores as a plain-text table, one line per town and the total."""
    head = f"{'town':<18}{'routes':>7}{'ok':>5}{'DS':>8}{'RC':>8}{'IP':>7}{'km':>8}  infractions/km"
    lines = [head, "-" * len(head)]

    def line(name: str, b: dict) -> str:
        inf = ", ".join(f"{k} {v:.2f}" for k, v in b["infractions_per_km"].items() if v) or "none"
        fmt = lambda v, w, p: f"{v:>{w}.{p}f}" if v is not None else f"{'-':>{w}}"  # noqa: E731
        return (f"{name:<18}{b['routes']:>7}{b['ok']:>5}{fmt(b['driving_score'], 8, 1)}"
                f"{fmt(b['route_completion'], 8, 1)}{fmt(b['infraction_penalty'], 7, 3)}{b['km']:>8.2f}  {inf}")

    lines += [line(t, b) for t, b in summary["towns"].items()]
    lines += ["-" * len(head), line("all", summary["all"])]
    return "\n".join(lines)
