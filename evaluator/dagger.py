"""Closed-loop (DAgger) error data (docs/mining.md): the base driver drives benchmark routes in the simulator, the
expert's control replacing its own at a share `beta` of its calls, while every frame is labelled with what the
expert would have done there (its control, and the waypoints of its rollout from that state: labels.expert_rollout).
The error data then holds the states the driver gets itself into, which offline mining over the expert's own
routes never sees.

    <out>/eval/          the evaluation (pd-eval's layout: results.json, logs/*.mcap, ordinary route logs that
                         `pd-describe <out>/eval` reads; each seed's frames are a run of their own, eval-seedN)
    <out>/mined.parquet  per frame: the driver's output and its deviations from the expert's labels, as offline
                         mining writes them, plus `before_infraction` (the frame lies within BEFORE_INFRACTION_S
                         of an infraction the driver went on to commit)
    <out>/mined.json     what it was mined from: the checkpoint and its hash, the benchmark, seeds and beta
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from promptdrive.common.controller import pid_controls
from promptdrive.common.definitions import FAULTS, sample_id
from promptdrive.common.errors import BadValue
from promptdrive.collector.logformat import DAGGER_LABELS
from promptdrive.common.outputs import OutputRefused, claim_output, read_json_object, write_json_atomic
from promptdrive.datasets.mined import mined_rows, read_mined, write_mined

from .mine import CLOSED_LOOP_KEY, MINED

BEFORE_INFRACTION_S = 2.0  # [s] frames this close before an infraction are marked
EVAL_DIR = "eval"
DAGGER_AGENTS = ("driver", "driver+guard")  # the pd-eval agents a DAgger rollout can drive with


def mine_closed_loop(bench, ckpt: str, out: Path, seeds: list[int], beta: float = 0.5, workers: int = 1,
                     agent_hz: float = 10.0, device: str = "cpu", quiet: bool = False,
                     eval_name: str = EVAL_DIR, agent: str = "driver") -> dict:
    """Drive `bench` with the driver checkpoint under DAgger mixing `beta`, then mine the logs; returns mined.json.
    Resumes: the evaluation resumes route by route, and the table is made again from the logs. `eval_name`: the
    evaluation's folder in `out`, which names its runs (`<eval_name>-seedN`): DAgger iterations name theirs apart,
    so that their sample ids differ. `agent`: the DAGGER_AGENTS kind that drives (driver+guard: the states the
    guarded driver reaches)."""
    from promptdrive.common.hashing import sha256_of

    from .agents import AgentSpec, trained_checkpoint
    from .run import LOGS_DIR, evaluate

    if agent not in DAGGER_AGENTS:
        raise BadValue(f"--agent {agent!r}: expected one of {', '.join(DAGGER_AGENTS)}")
    if not 0.0 <= beta < 1.0:
        raise BadValue(f"--beta {beta}: must be in [0, 1) (the share of agent calls the expert takes over)")
    out = claim_output(out, MINED)
    path, _ = trained_checkpoint(ckpt, "driver")
    out.mkdir(parents=True, exist_ok=True)
    asked = {"checkpoint": str(path), "benchmark": bench.name, "seeds": seeds, "beta": beta, "agent_hz": agent_hz}
    if agent != "driver":  # (folders mined before the choice existed resume as they were)
        asked["agent"] = agent
    key = out / CLOSED_LOOP_KEY
    before = read_json_object(key) if key.is_file() else None
    if before is not None and before != asked:  # refused before anything is rewritten: the mining stays resumable
        diff = ", ".join(sorted(k for k in asked.keys() | before.keys() if before.get(k) != asked.get(k)))
        raise OutputRefused(f"--out {out} was mined in closed loop with other settings ({diff} differ); rerun "
                            "with the same ones to resume, or give another --out")
    if before is None:
        write_json_atomic(key, asked)
    results = evaluate(bench, AgentSpec(agent, ckpt, device), seeds, out / eval_name, workers,
                       agent_hz=agent_hz, quiet=quiet, dagger_beta=beta)
    table = mined_table(sorted((out / eval_name / LOGS_DIR).glob("*.mcap")))
    g = results["_checkpoint"]["global_record"]
    write_mined(out, table, {
        "kind": "closed-loop", "benchmark": bench.name, "benchmark_checksum": bench.checksum, "seeds": seeds,
        "beta": beta, "agent": agent, "agent_hz": agent_hz,
        "before_infraction": int(np.sum(table.column("before_infraction"))),
        "driving_score": g.get("scores_mean", {}).get("score_composed"), "split": "closed-loop",
        "checkpoint": str(path), "checkpoint_sha256": sha256_of(Path(path) / "model.safetensors"),
        "corpus": None, "corpus_info_sha256": None, "eval": str(out / eval_name)})
    return read_mined(out)[0]


def mined_table(logs: list[Path]) -> pa.Table:
    """The mined rows of DAgger logs: per frame, the driver's answer in force (its waypoints, its control head's
    control, its uncertainty), the PID's controls of its waypoints, the deviations from the frame's expert labels,
    and whether an infraction follows within BEFORE_INFRACTION_S."""
    from promptdrive.collector.reader import RouteLog

    columns: dict[str, list] = {k: [] for k in ("sample_id", "waypoints", "own", "uncertainty", "speed", "truth_wp",
                                                "truth_ctl", "before_infraction")}
    for path in logs:
        log = RouteLog(path)
        if log.labels.get("kind") != DAGGER_LABELS:
            raise BadValue(f"{path}: not a DAgger log (its labels are the driven path, not the expert's rollout)")
        answers = log.agent_answers()
        frames = list(log.frames(sensors=False))
        infractions = sorted(float(i["time"]) for fr in frames for i in fr.infractions if i["kind"] in FAULTS)
        for frame in frames:
            answer = answers.get(frame.log_time_ns, {})
            if len(answer.get("waypoints", [])) != 4 or len(answer.get("own_control", [])) != 3:
                continue  # before the driver's first answer
            ahead = [t for t in infractions if 0.0 <= t - frame.time <= BEFORE_INFRACTION_S]
            columns["sample_id"].append(sample_id(frame.run, frame.route, frame.index))
            columns["waypoints"].append(answer["waypoints"])
            columns["own"].append(answer["own_control"])
            columns["uncertainty"].append(answer.get("uncertainty") or 0.0)
            columns["speed"].append(frame.ego.speed)
            columns["truth_wp"].append(frame.waypoints)
            columns["truth_ctl"].append([frame.ego.steer, frame.ego.throttle, frame.ego.brake])
            columns["before_infraction"].append(bool(ahead))
    waypoints = np.asarray(columns["waypoints"], np.float32).reshape(-1, 4, 2)
    return mined_rows(columns["sample_id"], waypoints, np.asarray(columns["own"], np.float32).reshape(-1, 3),
                      pid_controls(waypoints, np.asarray(columns["speed"], np.float32)), columns["uncertainty"],
                      np.asarray(columns["truth_wp"], np.float32).reshape(-1, 4, 2),
                      np.asarray(columns["truth_ctl"], np.float32).reshape(-1, 3), columns["before_infraction"])
