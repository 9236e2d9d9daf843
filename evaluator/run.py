"""A closed-loop evaluation: every route of a benchmark × every evaluation seed, driven by one agent in the
collector's route runner (same bicycle model, background traffic and infraction monitor), in worker processes.

    <out>/results.json                           the CARLA leaderboard's layout (_checkpoint: global_record,
                                                 progress, records), plus ours; rewritten after every route
    <out>/logs/RouteScenario_<id>_rep<seed>.mcap one log per evaluated route (the collector's format, plus
                                                 /agent/output)

The same command resumes a killed evaluation: finished records are kept, the rest are driven.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from promptdrive.collector.collect import DiskFull, file_sha256, log_damage
from promptdrive.collector.config import CollectConfig, RouteSpec
from promptdrive.common.engine import map_jobs
from promptdrive.collector.expert import EXPERT_VERSION
from promptdrive.common.outputs import OutputKind, OutputRefused, claim_output, read_json_object, write_json_atomic
from promptdrive.collector.reader import LogError, RouteLog
from promptdrive.common.definitions import INFRACTION_KINDS, LEADERBOARD_NAMES
from promptdrive.common.errors import PromptDriveError, disk_full
from promptdrive.common.hashing import json_digest

from .abilities import ability_scores, encounters
from .agents import MODELS, PRIVILEGED, AgentSpec, make_agent, model_digest
from .benchmarks import Benchmark, traffic_seed

RESULTS_FILE = "results.json"
LOGS_DIR = "logs"
RESULTS_VERSION = 2  # 2: scores_std_dev and infractions per km as the leaderboard's
CARLA_EMPTY = ("min_speed_infractions", "yield_emergency_vehicle_infractions", "scenario_timeouts")
STATUS = {  # the route row's failure -> the leaderboard's status
    "route_deviation": "Failed - Agent deviated from the route", "blocked": "Failed - Agent got blocked",
    "timeout": "Failed - Agent timed out", "agent_error": "Failed - Agent crashed",
    "agent_timeout": "Failed - Agent took too long to respond", "error": "Failed - Simulation crashed",
}


def _is_evaluation(folder: Path) -> bool:
    data = read_json_object(folder / RESULTS_FILE)
    if data is not None:
        return "_checkpoint" in data
    # One killed before its first route ended: only its logs folder, holding route logs or their temporary files.
    logs = folder / LOGS_DIR
    return ({p.name for p in folder.iterdir()} == {LOGS_DIR} and logs.is_dir() and not logs.is_symlink()
            and all(p.is_file() and (p.suffix == ".mcap" or ".tmp-" in p.name) for p in logs.iterdir()))


EVALUATION = OutputKind("evaluation", f"one holds the {RESULTS_FILE} of pd-eval (or only its logs/, of one killed "
                        "before its first route ended)", _is_evaluation)

_workers: dict = {}  # per worker process: backends by simulator, the driver agent


def route_id(route: RouteSpec, seed: int) -> str:
    return f"RouteScenario_{route.index}_rep{seed}"


def _eval_one(job: tuple) -> dict:
    """Worker entry: drive one route with one evaluation seed; a crash becomes a failed record."""
    from promptdrive.collector.backends.base import make_backend
    from promptdrive.collector.collect import crash_row
    from promptdrive.collector.runner import run_route

    route, seed, spec, out, sensors, agent_hz, agent_timeout, scenarios, dagger_beta = job
    started = time.perf_counter()
    log = Path(out) / LOGS_DIR / f"{route_id(route, seed)}.mcap"
    config = CollectConfig(routes=1, simulator=route.simulator, towns=[route.town], seed=seed, sensors=sensors,
                           scenarios=scenarios)
    try:
        backend = _workers.get(route.simulator)
        if backend is None:
            backend = _workers[route.simulator] = make_backend(route.simulator)
        agent = _workers.get(spec) if spec.name in MODELS else None
        if agent is None:
            agent = make_agent(spec)
            if spec.name in MODELS:  # a model is loaded once per worker
                _workers[spec] = agent
        # DAgger logs are described into a corpus: each seed's frames need their own sample ids (run/route/frame).
        run_name = Path(out).name if dagger_beta is None else f"{Path(out).name}-seed{seed}"
        row = run_route(backend, route, config, run_name, log, agent=agent, agent_hz=agent_hz,
                        agent_timeout=agent_timeout, traffic_seed=traffic_seed(route, seed), dagger_beta=dagger_beta,
                        agent_privileged=spec.name in PRIVILEGED)
    except OSError as e:
        if disk_full(e):
            raise  # a full disk stops the evaluation (evaluate says so): it is no route's crash
        row = crash_row(route, e, started, _workers)
    except Exception as e:  # noqa: BLE001 - a crash of one route is recorded and the run goes on
        row = crash_row(route, e, started, _workers)
    return record_of(route, seed, spec, row, log if log.is_file() else None)


def record_of(route: RouteSpec, seed: int, spec: AgentSpec, row: dict, log: Path | None) -> dict:
    """A leaderboard record (statistics_manager.py's fields) of one route's index row, plus ours."""
    infractions: dict[str, list[str]] = {v: [] for v in LEADERBOARD_NAMES.values()}
    infractions.update({k: [] for k in CARLA_EMPTY})
    events, met = [], []
    if log is not None:
        try:
            route_log = RouteLog(log)
            events, met = route_log.infractions, encounters(route_log)
        except LogError:
            events, met = [], []
    for e in events:
        where = f"at (x={e['x']:.1f}, y={e['y']:.1f})"
        who = f" with {e['actor_class']} (id={e['actor_id']})" if e.get("actor_id") else ""
        infractions[LEADERBOARD_NAMES[e["kind"]]].append(f"{e['kind']}{who} {where} t={e['time']:.1f} s"
                                                          + (f": {e['detail']}" if e.get("detail") else ""))
    failure = row["failure"]
    crashed = failure.startswith("error")
    if not failure:
        status = "Perfect" if not events else "Completed"
    else:
        status = STATUS.get(failure.split(":")[0], f"Failed - {failure}")
    # A route the simulation crashed on counts 0, as Bench2Drive counts a missing route.
    scores = {"score_route": 0.0 if crashed else row["route_completion"],
              "score_penalty": 0.0 if crashed else row["infraction_penalty"],
              "score_composed": 0.0 if crashed else row["driving_score"]}
    return {
        "route_id": route_id(route, seed), "index": route.index, "status": status, "infractions": infractions,
        "scores": scores,
        "meta": {"route_length": row["length_m"], "duration_game": row["sim_time_s"],
                 "duration_system": row["wall_time_s"]},
        "seed": seed, "traffic_seed": traffic_seed(route, seed), "simulator": route.simulator, "town": route.town,
        "density": route.density, "weather": route.weather, "agent": spec.name, "agent_mode": spec.mode,
        "failure": failure, "driven_m": row["driven_m"], "frames": row["frames"],
        "infraction_counts": {k: row.get(f"n_{k}", 0) for k in INFRACTION_KINDS},
        "agent_calls": row.get("agent_calls", 0), "agent_latency_p50_ms": row.get("agent_latency_p50_ms"),
        "agent_latency_p95_ms": row.get("agent_latency_p95_ms"), "requeries": row.get("requeries", 0),
        "parse_failures": row.get("parse_failures", 0), "uncertainty_triggers": row.get("uncertainty_triggers", 0),
        "abilities": met,
        "log": f"{LOGS_DIR}/{log.name}" if log is not None else "",
        # What a resume checks the log against (a record of a log cut or changed since is driven again).
        "log_bytes": log.stat().st_size if log is not None else None,
        "log_sha256": file_sha256(log) if log is not None else None,
    }


def global_record(records: list[dict], planned: int, seeds: list[int]) -> dict:
    """The leaderboard's global record (statistics_manager.py, leaderboard 2.x) and ours beside it.

    The leaderboard's fields as it computes them: `scores_mean` over the planned routes (a missing one counts 0),
    `scores_std_dev` the std (n − 1) over the records (routes × seeds), `infractions` per km of completed route
    (Σ route length × RC, at least 1 m). Ours, named as such: `scores_std_dev_over_seeds` (the std (n − 1) of the
    per-seed means: the paper's Table I ±), `per_seed`, `per_town`, `driven_km` and `infractions_per_driven_km`
    (the distance the car drove, off the route included), the success rate (completed without infractions)."""
    keys = ("score_composed", "score_route", "score_penalty")
    per_route = planned // max(len(seeds), 1)
    per_seed = []
    for s in seeds:
        rs = [r for r in records if r["seed"] == s]
        per_seed.append({k: sum(r["scores"][k] for r in rs) / max(per_route, 1) for k in keys})
    means = {k: sum(r["scores"][k] for r in records) / max(planned, 1) for k in keys}
    if planned > 1:
        spread = {k: float(np.sqrt(sum((r["scores"][k] - means[k]) ** 2 for r in records) / (planned - 1)))
                  for k in keys}
    else:
        spread = dict.fromkeys(keys, 0.0)
    seed_std = {k: float(np.std([p[k] for p in per_seed], ddof=1)) if len(per_seed) > 1 else 0.0 for k in keys}
    completed_km = max(sum(r["meta"]["route_length"] / 1000 * r["scores"]["score_route"] / 100 for r in records),
                       0.001)
    driven_km = sum(r["driven_m"] for r in records) / 1000.0

    def per_km(km: float, digits: int) -> dict:
        return {LEADERBOARD_NAMES[k]: round(sum(r["infraction_counts"][k] for r in records) / km, digits)
                if km > 0 else 0.0 for k in INFRACTION_KINDS}

    towns = sorted({r["town"] for r in records})
    per_town = {t: {k: round(float(np.mean([r["scores"][k] for r in records if r["town"] == t])), 3) for k in keys}
                for t in towns}
    latencies = [r["agent_latency_p50_ms"] for r in records if r.get("agent_latency_p50_ms") is not None]
    tails = [r["agent_latency_p95_ms"] for r in records if r.get("agent_latency_p95_ms") is not None]
    return {
        "index": -1, "route_id": -1, "status": "Completed" if len(records) == planned else "Started",
        # The leaderboard's rounding: means to 6 digits, std and infractions to 3.
        "scores_mean": {k: round(v, 6) for k, v in means.items()},
        "scores_std_dev": {k: round(v, 3) for k, v in spread.items()},
        "infractions": per_km(completed_km, 3),
        "meta": {"total_length": round(sum(r["meta"]["route_length"] for r in records), 2),
                 "duration_game": round(sum(r["meta"]["duration_game"] for r in records), 2),
                 "duration_system": round(sum(r["meta"]["duration_system"] for r in records), 2),
                 "exceptions": [[r["route_id"], r["index"], r["status"]] for r in records
                                if r["status"].startswith("Failed")]},
        "scores_std_dev_over_seeds": {k: round(v, 3) for k, v in seed_std.items()},
        "per_seed": [{"seed": s, **{k: round(v, 3) for k, v in p.items()}} for s, p in zip(seeds, per_seed)],
        "per_town": per_town,
        "success_rate": round(sum(r["status"] == "Perfect" for r in records) / max(planned, 1), 4),
        "completed_km": round(completed_km, 3), "driven_km": round(driven_km, 3),
        "infractions_per_driven_km": per_km(driven_km, 4),
        "requeries": sum(r["requeries"] for r in records), "parse_failures": sum(r["parse_failures"] for r in records),
        "uncertainty_triggers": sum(r.get("uncertainty_triggers", 0) for r in records),
        "abilities": ability_scores(records),
        # Per route p50 / p95 of the agent's calls, the median over routes.
        "agent_latency_p50_ms": round(float(np.median(latencies)), 3) if latencies else None,
        "agent_latency_p95_ms": round(float(np.median(tails)), 3) if tails else None,
    }


def seed_std(g: dict) -> dict:
    """The std (n − 1) over seeds of the per-seed means (Table I's ±): our field, or in a results.json of version 1
    the leaderboard's field, which then held it."""
    return g.get("scores_std_dev_over_seeds", g["scores_std_dev"])


def results_of(bench: Benchmark, spec: AgentSpec, seeds: list[int], records: list[dict], settings: dict,
               wall: float) -> dict:
    planned = len(bench.routes) * len(seeds)
    records = sorted(records, key=lambda r: (r["seed"], r["index"]))
    g = global_record(records, planned, seeds)
    done = len(records) == planned
    return {
        "_checkpoint": {"global_record": g, "progress": [len(records), planned], "records": records},
        "entry_status": "Finished" if done else "Started", "eligible": done,
        "labels": ["Avg. driving score", "Avg. route completion", "Avg. infraction penalty",
                   "Collisions with pedestrians", "Collisions with vehicles", "Collisions with layout",
                   "Red lights infractions", "Stop sign infractions", "Off-road infractions", "Route deviations",
                   "Route timeouts", "Agent blocked"],
        "values": [g["scores_mean"]["score_composed"], g["scores_mean"]["score_route"],
                   g["scores_mean"]["score_penalty"], *(g["infractions"][LEADERBOARD_NAMES[k]] for k in (
                       "collision_pedestrian", "collision_vehicle", "collision_static", "red_light", "stop_sign",
                       "outside_route_lanes", "route_deviation", "timeout", "blocked"))],
        "promptdrive": {"results_version": RESULTS_VERSION, "benchmark": bench.name,
                        "benchmark_version": bench.version, "benchmark_checksum": bench.checksum,
                        "agent": asdict(spec), "seeds": seeds, **settings, "wall_time_s": round(wall, 2)},
    }


def _write_results(out: Path, results: dict) -> None:
    results["promptdrive"]["results_sha256"] = _results_digest(results)
    write_json_atomic(out / RESULTS_FILE, results)


def _results_digest(results: dict) -> str:
    """The sha256 of everything in a results.json but this digest itself."""
    meta = {k: v for k, v in results.get("promptdrive", {}).items() if k != "results_sha256"}
    return json_digest({**results, "promptdrive": meta}, length=64)


class ResultsDamaged(PromptDriveError):
    """A results.json whose content does not match its checksum: edited or damaged, never used as a result."""


def verify_results(path: Path, results: dict) -> None:
    """ResultsDamaged unless `results` (read from `path`) matches the checksum it was written with; a file written
    before results carried one (no results_sha256) is taken as it is."""
    recorded = results.get("promptdrive", {}).get("results_sha256") if isinstance(results, dict) else None
    if recorded is not None and recorded != _results_digest(results):
        raise ResultsDamaged(f"{path}: its content does not match the checksum it was written with (edited or "
                             "damaged); it is not used: evaluate again into a new --out")


def evaluate(bench: Benchmark, spec: AgentSpec, seeds: list[int], out: Path, workers: int = 1,
             sensors: str = "all", agent_hz: float = 10.0, agent_timeout: float | None = 30.0,
             quiet: bool = False, dagger_beta: float | None = None, engine: str = "pool",
             ray_address: str | None = None) -> dict:
    """Run (or resume) the evaluation into `out`; returns the results (also in out/results.json). `dagger_beta`:
    DAgger mining's mixing (runner.run_route), recorded in the settings."""
    out = claim_output(out, EVALUATION)
    settings = {"sensors": sensors, "agent_hz": agent_hz, "agent_timeout_s": agent_timeout}
    if dagger_beta is not None:
        settings["dagger_beta"] = dagger_beta
    if spec.name == "expert" or dagger_beta is not None:
        # Where the expert drives or labels, its version is part of what was measured (and resumed).
        settings["expert_version"] = EXPERT_VERSION
    content = model_digest(spec)
    if content is not None:  # the model's files, so that a resume never mixes two models under one path
        settings["agent_content"] = content
    done: dict[str, dict] = {}
    previous = read_json_object(out / RESULTS_FILE)
    if previous is not None:
        verify_results(out / RESULTS_FILE, previous)
        mine = {"benchmark_checksum": bench.checksum, "agent": asdict(spec), "seeds": seeds, **settings}
        theirs = dict(previous.get("promptdrive", {}))
        if isinstance(theirs.get("agent"), dict):  # fields added to AgentSpec since it was written take defaults
            theirs["agent"] = {**asdict(AgentSpec(spec.name)), **theirs["agent"]}
        diff = sorted(k for k in mine if theirs.get(k) != mine[k])
        if diff:
            raise OutputRefused(f"--out {out} holds an evaluation with other settings ({', '.join(diff)} differ); "
                                "choose another --out or rerun with the same flags to resume")
        for r in previous["_checkpoint"]["records"]:
            if not r["log"]:
                continue  # a route that left no log is driven again
            damage = log_damage(out / r["log"], r["log"], r.get("log_bytes"), r.get("log_sha256"), "its record's")
            if damage:
                print(f"pd-eval: {r['route_id']}: {damage}; the route is driven again", file=sys.stderr)
                continue
            done[r["route_id"]] = r
        for r in done.values():
            if "abilities" not in r:  # a record of results version 1: its encounters, from its log
                try:
                    r["abilities"] = encounters(RouteLog(out / r["log"]))
                except LogError:
                    r["abilities"] = []
    (out / LOGS_DIR).mkdir(parents=True, exist_ok=True)
    for stale in (out / LOGS_DIR).glob("*.tmp-*"):
        stale.unlink()
    jobs = [(r, s, spec, str(out), sensors, agent_hz, agent_timeout, bench.scenarios, dagger_beta)
            for s in seeds for r in bench.routes if route_id(r, s) not in done]
    if done and not quiet:
        print(f"resuming {out}: {len(done)} of {len(done) + len(jobs)} routes already evaluated", file=sys.stderr)
    records = list(done.values())
    started = time.perf_counter()
    wall_before = (previous or {}).get("promptdrive", {}).get("wall_time_s", 0.0) if done else 0.0
    bar = tqdm(total=len(records) + len(jobs), initial=len(records), unit="route", desc=f"pd-eval {spec.name}",
               disable=quiet, file=sys.stderr, dynamic_ncols=True)
    workers = max(1, min(workers, len(jobs) or 1))
    try:
        # One worker runs in this process, with torch's threads as they are (the workers' init is for many).
        init = _worker_init if workers > 1 else None
        for record in map_jobs(_eval_one, jobs, engine, workers, ray_address, init, ordered=False):
            records.append(record)
            _write_results(out, results_of(bench, spec, seeds, records, settings,
                                           wall_before + time.perf_counter() - started))
            bar.set_postfix_str(f"last {record['route_id']} DS {record['scores']['score_composed']:.1f}")
            bar.update(1)
    except OSError as e:
        if not disk_full(e):
            raise
        for stale in (out / LOGS_DIR).glob("*.tmp-*"):
            stale.unlink()
        raise DiskFull(f"--out {out}: the disk is full ({e.strerror}); the routes results.json holds are kept "
                       "and no partial log is left: free some space and rerun the same command to resume") from None
    finally:
        bar.close()
    results = results_of(bench, spec, seeds, records, settings, wall_before + time.perf_counter() - started)
    _write_results(out, results)
    return results


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)  # one worker per core already
    except ImportError:
        pass
