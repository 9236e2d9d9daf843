"""What a driver with a target-speed head decides, what its affordance flags find, and where its evaluated runs
end and lose (docs/evaluation.md, seventh and eighth steps). Prints; writes nothing.

    python benchmarks/driver_diagnostics.py speeds CKPT CORPUS   # the head by the expert's cause, standing or moving
    python benchmarks/driver_diagnostics.py flags CKPT CORPUS    # the light and sign flags: found, AUC, mixed up
    python benchmarks/driver_diagnostics.py ends EVAL            # per run: who holds the car in its last answers
    python benchmarks/driver_diagnostics.py penalties EVAL       # -log of the penalty per run, by infraction kind
"""

from __future__ import annotations

import argparse
import collections
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

GO_TARGET = 1.0  # [m/s] a standing row whose expert target is at least this is a drive-off (the trainer's figure)


def speeds(ckpt: str, corpus: Path, rows: int) -> None:
    """The head's hold share and expected speed per (cause, standing or moving, expert goes or holds) over the
    first `rows` validation rows; then the train split's standing drive-offs by what came before them."""
    import pyarrow.compute as pc
    import pyarrow.dataset as ds
    import torch

    from promptdrive.common.definitions import STOPPED_SPEED
    from promptdrive.evaluator.agents import DriverAgent
    from promptdrive.trainer.data import DRIVER_TASKS, CorpusStream, driver_columns
    from promptdrive.trainer.driver import HOLD_SHARE, target_speed_of

    agent = DriverAgent(ckpt)
    columns = driver_columns(agent.preset.encoder) + ["facts"]
    stream = CorpusStream(corpus, "validation", columns, 64, 0, 0.0, agent.preset.encoder.lidar_input,
                          infinite=False, workers=0, tasks=DRIVER_TASKS)
    stats: dict = collections.defaultdict(lambda: np.zeros(4))  # rows, held, head's speed, expert's speed
    seen = 0
    with torch.no_grad():
        for batch in stream:
            speed, hold = target_speed_of(agent.model(batch)["target_speed_logits"])
            for k in range(len(speed)):
                label = float(batch["target_speed"][k])
                key = (batch["facts"][k]["cause"], "standing" if batch["speed"][k] < STOPPED_SPEED else "moving",
                       "go" if label >= GO_TARGET else "hold")
                stats[key] += (1, float(hold[k] >= HOLD_SHARE), float(speed[k]), label)
            seen += len(speed)
            if seen >= rows:
                break
    print(f"{seen} validation rows of {corpus}, {ckpt}")
    for key, (n, held, head, expert) in sorted(stats.items()):
        if n >= 10:
            print(f"  {' / '.join(key)}: {n:.0f} rows, held {held / n:.2f}, head {head / n:.1f} m/s, "
                  f"expert {expert / n:.1f} m/s")
    table = ds.dataset(corpus / "data", format="parquet").to_table(
        columns=["split", "task", "frame", "speed", "throttle", "brake", "stood_s"])
    offs = table.filter(pc.and_(pc.and_(pc.equal(table["split"], "train"), pc.equal(table["task"], 1)),
                                pc.and_(pc.less(table["speed"], STOPPED_SPEED),
                                        pc.greater(table["throttle"], table["brake"]))))
    start, stood = offs["frame"].to_numpy() == 0, np.nan_to_num(offs["stood_s"].to_numpy(zero_copy_only=False)) > 0
    print(f"train split, standing drive-offs: {offs.num_rows} — {int(start.sum())} route starts, "
          f"{int((~start & ~stood).sum())} after less than a logged frame standing, "
          f"{int((~start & stood).sum())} after the car had stood")


def flags(ckpt: str, corpus: Path, rows: int) -> None:
    """The affordance head's light and stop-sign flags over the first `rows` validation rows: where each is set,
    the share found at p ≥ 0.5, the precision there and the ranking AUC; then how often each fires where the other
    is set (a sign flagged at a red or yellow light close ahead, a light at a sign close ahead)."""
    import torch

    from promptdrive.evaluator.agents import DriverAgent
    from promptdrive.trainer.data import (
        AFFORDANCE_FLAGS, DRIVER_TASKS, CorpusStream, affordance_labels, driver_columns,
    )

    agent = DriverAgent(ckpt)
    columns = driver_columns(agent.preset.encoder) + ["facts"]
    stream = CorpusStream(corpus, "validation", columns, 64, 0, 0.0, agent.preset.encoder.lidar_input,
                          infinite=False, workers=0, tasks=DRIVER_TASKS)
    p, truth = [], []
    with torch.no_grad():
        for batch in stream:
            p.append(torch.sigmoid(agent.model(batch)["affordance_logits"][:, :2]).numpy())
            truth += [affordance_labels(f)[1][:2] for f in batch["facts"]]
            if len(truth) >= rows:
                break
    p, truth = np.concatenate(p), np.array(truth) > 0.5
    print(f"{len(truth)} validation rows of {corpus}, {ckpt}")
    for k, name in enumerate(AFFORDANCE_FLAGS[:2]):
        said, set_ = p[:, k] >= 0.5, truth[:, k]
        ranks = np.empty(len(p))
        ranks[np.argsort(p[:, k])] = np.arange(len(p))
        auc = (ranks[set_].mean() - (set_.sum() - 1) / 2) / max((~set_).sum(), 1) if set_.any() else float("nan")
        print(f"  {name}: set in {set_.sum()}, found {(said & set_).sum() / max(set_.sum(), 1):.2f}, precision "
              f"{(said & set_).sum() / max(said.sum(), 1):.2f}, AUC {auc:.2f}; fires where the other is set: "
              f"{said[truth[:, 1 - k]].mean() if truth[:, 1 - k].any() else float('nan'):.2f}")


def penalties(evals: Path) -> None:
    """Where an evaluation's IS goes: per infraction kind, -log of its penalty factor, summed over the runs and
    divided by their number (the IS of a run is exp of minus the sum over kinds)."""
    import json

    from promptdrive.collector.infractions import PENALTY

    records = json.loads((evals / "results.json").read_text())["_checkpoint"]["records"]
    loss = collections.Counter()
    for r in records:
        for kind, n in r["infraction_counts"].items():
            if kind in PENALTY:
                loss[kind] += -n * float(np.log(PENALTY[kind]))
    print(f"{evals}: {len(records)} runs; -log penalty per run: "
          + ", ".join(f"{k} {v / len(records):.2f}" for k, v in loss.most_common() if v))


def ends(evals: Path, last: int) -> None:
    """Per evaluated run: the guard's reasons over its last `last` answers, and how far ahead the driver's own plan
    (the guard's proposal, else the driven plan) put its first waypoint at the end."""
    from promptdrive.collector.reader import RouteLog

    for path in sorted((evals / "logs").glob("*.mcap")):
        answers = RouteLog(path).agent_answers()
        times = sorted(answers)[-last:]
        reasons = collections.Counter(answers[t].get("guard_reason") or "none" for t in times)
        end = answers[times[-1]]
        plan = end.get("proposal_waypoints") or end.get("waypoints")
        ahead = f"{float(np.linalg.norm(plan[0])):.2f} m" if plan else "—"
        print(f"{path.stem}: guard over the last {len(times)} answers {dict(reasons)}; the plan's first waypoint "
              f"{ahead} ahead")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speeds")
    s.add_argument("ckpt")
    s.add_argument("corpus", type=Path)
    s.add_argument("--rows", type=int, default=3000)
    f = sub.add_parser("flags")
    f.add_argument("ckpt")
    f.add_argument("corpus", type=Path)
    f.add_argument("--rows", type=int, default=4000)
    sub.add_parser("penalties").add_argument("evals", type=Path)
    e = sub.add_parser("ends")
    e.add_argument("evals", type=Path)
    e.add_argument("--last", type=int, default=100)
    args = p.parse_args()
    if args.what == "speeds":
        speeds(args.ckpt, args.corpus, args.rows)
    elif args.what == "flags":
        flags(args.ckpt, args.corpus, args.rows)
    elif args.what == "penalties":
        penalties(args.evals)
    else:
        ends(args.evals, args.last)


if __name__ == "__main__":
    main()
