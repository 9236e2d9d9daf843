"""Table II that says how the LM changed the driver (docs/evaluation.md, "What the LM's corrections did"): two
evaluations of one benchmark and seeds, the driver alone and driver+lm with the same driver, compared route by
route:

- corrections: the answers where the driver's uncertainty reached the threshold and the LM was asked; of those,
  the ones whose control differs from the driver's proposal (the LM changed something);
- against the expert: at every recorded frame whose answer was a correction, the expert's own control at that
  frame (/expert/decision, logged beside whoever drives) against the LM's and against the driver's proposal
  (summed |Δ| of steer, throttle and brake): how often the LM was the closer;
- infractions avoided and caused: per kind, what the driver alone had on that route and seed that driver+lm did
  not, and the reverse; DS and RC of both.

    pd-eval corrections evals/driver evals/driver+lm [--md FILE]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from promptdrive.collector.reader import RouteLog
from promptdrive.common.definitions import INFRACTION_KINDS
from promptdrive.common.errors import BadValue

from .table import load_results

CHANGED = 0.05  # summed |Δ control| above which a correction changed the driver's proposal


def _l1(a, b) -> float:
    return float(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)).sum())


def route_corrections(log: Path) -> dict:
    """What one driver+lm log says of its corrections (module doc)."""
    route_log = RouteLog(log)
    answers, decisions = route_log.agent_answers(), route_log.expert_decisions()
    asked = changed = compared = closer = 0
    last_asked = None
    for t in sorted(answers):
        a = answers[t]
        if not a.get("uncertainty_triggered") or len(a.get("proposal", [])) != 3:
            continue
        held = [a["steer"], a["throttle"], a["brake"]]
        key = (tuple(held), tuple(a["proposal"]), a.get("text", ""))
        if key != last_asked:  # a frame holds its answer until the next: count each answer once
            asked += 1
            changed += _l1(held, a["proposal"]) > CHANGED
            last_asked = key
        expert = decisions.get(t, {}).get("control")
        if expert is not None and len(expert) == 3:
            compared += 1
            closer += _l1(held, expert) < _l1(a["proposal"], expert)
    return {"corrections": asked, "changed": changed, "frames_compared": compared, "lm_closer": closer}


def compare(driver_dir: Path, corrected_dir: Path) -> tuple[list[dict], dict]:
    """Per route (and seed) rows and their totals; refuses evaluations of other benchmarks, seeds or drivers."""
    a, b = load_results([driver_dir, corrected_dir])
    pa_, pb = a["promptdrive"], b["promptdrive"]
    if pa_.get("agent", {}).get("name") != "driver" or pb.get("agent", {}).get("name") != "driver+lm":
        raise BadValue(f"{driver_dir}, {corrected_dir}: expected an evaluation of --agent driver, then one of "
                       f"--agent driver+lm (got {pa_.get('agent', {}).get('name')} and "
                       f"{pb.get('agent', {}).get('name')})")
    if pa_.get("agent", {}).get("ckpt") != pb.get("agent", {}).get("ckpt"):
        raise BadValue(f"{corrected_dir}: its driver ({pb['agent'].get('ckpt')}) is not the one of {driver_dir} "
                       f"({pa_['agent'].get('ckpt')}): the comparison would not be of one driver")
    for key in ("benchmark_checksum", "seeds"):
        if pa_.get(key) != pb.get(key):
            raise BadValue(f"{driver_dir}, {corrected_dir}: other {key} ({pa_.get(key)} and {pb.get(key)})")
    alone = {r["route_id"]: r for r in a["_checkpoint"]["records"]}
    rows = []
    for r in sorted(b["_checkpoint"]["records"], key=lambda r: (r["seed"], r["index"])):
        base = alone.get(r["route_id"])
        if base is None:
            continue
        counts = route_corrections(Path(corrected_dir) / r["log"]) if r["log"] else {
            "corrections": 0, "changed": 0, "frames_compared": 0, "lm_closer": 0}
        avoided = {k: base["infraction_counts"].get(k, 0) - r["infraction_counts"].get(k, 0) for k in INFRACTION_KINDS}
        rows.append({"route_id": r["route_id"], "town": r["town"],
                     "ds": (base["scores"]["score_composed"], r["scores"]["score_composed"]),
                     "rc": (base["scores"]["score_route"], r["scores"]["score_route"]), **counts,
                     "avoided": {k: n for k, n in avoided.items() if n > 0},
                     "caused": {k: -n for k, n in avoided.items() if n < 0}})
    totals = {k: sum(row[k] for row in rows) for k in ("corrections", "changed", "frames_compared", "lm_closer")}
    for side in ("avoided", "caused"):
        merged: dict[str, int] = {}
        for row in rows:
            for k, n in row[side].items():
                merged[k] = merged.get(k, 0) + n
        totals[side] = merged
    totals["ds"] = tuple(float(np.mean([row["ds"][i] for row in rows])) if rows else 0.0 for i in (0, 1))
    totals["rc"] = tuple(float(np.mean([row["rc"][i] for row in rows])) if rows else 0.0 for i in (0, 1))
    return rows, totals


def _kinds(counts: dict) -> str:
    return ", ".join(f"{k} {n}" for k, n in sorted(counts.items())) or "—"


HEADER = "| route | town | DS driver → +LM |"


def markdown(rows: list[dict], totals: dict) -> str:
    head = ("| route | town | DS driver → +LM | RC driver → +LM | corrections | changed | LM closer to the expert "
            "| infractions avoided | infractions caused |\n|---|---|---|---|---|---|---|---|---|\n")

    def line(name, town, r) -> str:
        closer = f"{r['lm_closer']}/{r['frames_compared']}" if r["frames_compared"] else "—"
        return (f"| {name} | {town} | {r['ds'][0]:.1f} → {r['ds'][1]:.1f} | {r['rc'][0]:.1f} → {r['rc'][1]:.1f} | "
                f"{r['corrections']} | {r['changed']} | {closer} | {_kinds(r['avoided'])} | {_kinds(r['caused'])} |\n")

    return head + "".join(line(r["route_id"], r["town"], r) for r in rows) + line("**all**", "", totals)
