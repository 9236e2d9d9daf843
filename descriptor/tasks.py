"""Tasks 2 and 3 from the base driving model's error data (docs/corpus.md, "Tasks 2 and 3").

`pd-mine` writes, per sample id, what the base driver proposed and how far it was from the expert; an ErrorRule
(datasets/mined.py) flags its error frames. A corpus build with `--tasks 1,2,3 --errors mined/X` then gives every
mined frame its labels (`error`, `error_rule`, `proposal`, `deviations` on all of its rows) and renders extra rows:

- an error frame becomes a task-2 row (re-query) with probability `task2` and a task-3 row (correction) otherwise
  (a frame whose proposal's controls and waypoints agree within REQUERY_DISAGREEMENT is always task 3, or no row
  when only task 2 is built: the lm agent would not re-query there),
  the paper's 20 % / 80 % (one reading of its "20/80"; the other, a mix of task-2 and task-3 rows at those shares
  of all error rows, is the same thing in expectation), when drawn in by `error_share`;
- a non-error frame becomes a task-3 row whose answer keeps the proposal with probability `keep_share`, so the LM
  learns when not to correct.

Every draw is a hash of the seed and the sample id: the same corpus comes out of any number of workers, and a
rebuild is byte-identical. Task-1 rows are all kept; the ratio of error rows to task-1 rows is set by `error_share`
(and, for the keep rows, `keep_share`) and counted in info.json.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from promptdrive.common.hashing import uniform_of
from promptdrive.common.errors import BadValue, PromptDriveError
from promptdrive.common.definitions import HORIZONS, REQUERY_DISAGREEMENT
from promptdrive.datasets.mined import ErrorRule, read_mined

from .facts import Proposal

TASK_DRIVE, TASK_REQUERY, TASK_CORRECTION = 1, 2, 3
_DEVIATIONS = ("waypoint_l1", "d_steer", "d_throttle", "d_brake", "pid_disagreement")


@dataclass(frozen=True)
class TaskMix:
    """Which rows a build makes of the error data; recorded in info.json and the card."""

    tasks: tuple[int, ...] = (TASK_DRIVE,)
    # Share of the error rows that are task 2, among the error frames whose proposal disagrees past the re-query
    # trigger (the others are task 3): the realised task-2 share is lower, counted in info.json's task_counts
    task2: float = 0.2
    error_share: float = 1.0  # share of the error frames that get an error row
    keep_share: float = 0.1  # share of the non-error mined frames that get a task-3 "keep it" row
    seed: int = 0

    def __post_init__(self) -> None:
        if TASK_DRIVE not in self.tasks or not set(self.tasks) <= {1, 2, 3}:
            raise BadValue(f"--tasks {','.join(map(str, self.tasks))}: expected 1 and any of 2, 3 (e.g. 1,2,3)")
        for name in ("task2", "error_share", "keep_share"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise BadValue(f"{_FLAGS[name]} {value}: must be in [0, 1]")

    @property
    def errors_needed(self) -> bool:
        return len(self.tasks) > 1

    def tasks_of(self, sample_id: str, error: bool, disagreement: float) -> list[int]:
        """The extra tasks (2, 3) a mined frame gets besides its task-1 row. A re-query needs a proposal whose
        controls and waypoints disagree past the trigger the lm agent re-queries on (REQUERY_DISAGREEMENT): an LM
        is taught to answer again only where it will be asked to."""
        if error:
            if uniform_of("error", self.seed, sample_id) >= self.error_share:
                return []
            requery = TASK_REQUERY in self.tasks and disagreement > REQUERY_DISAGREEMENT
            if TASK_CORRECTION not in self.tasks:  # one error task built: every error row is of it
                return [TASK_REQUERY] if requery else []
            if not requery:
                return [TASK_CORRECTION]
            return [TASK_REQUERY if uniform_of("task", self.seed, sample_id) < self.task2 else TASK_CORRECTION]
        if TASK_CORRECTION in self.tasks and uniform_of("keep", self.seed, sample_id) < self.keep_share:
            return [TASK_CORRECTION]
        return []

    def to_dict(self) -> dict:
        return {"tasks": list(self.tasks), "task2": self.task2, "task3": round(1.0 - self.task2, 6),
                "error_share": self.error_share, "keep_share": self.keep_share, "seed": self.seed,
                "requery_above": REQUERY_DISAGREEMENT}


_FLAGS = {"task2": "--mix task2=", "error_share": "--error-share", "keep_share": "--keep-share"}


def parse_mix(text: str) -> float:
    """`task2=0.2,task3=0.8` (either alone, or both summing to 1) -> task 2's share."""
    shares = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        if key not in ("task2", "task3"):
            raise BadValue(f"--mix {text}: expected task2=SHARE,task3=SHARE, got {item!r}")
        try:
            shares[key] = float(value)
        except ValueError:
            raise BadValue(f"--mix {text}: {key} must be a number, got {value!r}") from None
    if not shares:
        raise BadValue(f"--mix {text!r}: expected task2=SHARE,task3=SHARE")
    if len(shares) == 2 and abs(shares["task2"] + shares["task3"] - 1.0) > 1e-9:
        raise BadValue(f"--mix {text}: task2 and task3 must sum to 1 (every error row is one of them)")
    return shares["task2"] if "task2" in shares else 1.0 - shares["task3"]


def parse_rule(text: str) -> ErrorRule:
    """`pedal=0.2,steer=0.1,waypoint_m=1.0` or `target_share=0.2` -> ErrorRule (unnamed fields keep defaults)."""
    names = {f: type(v) for f, v in asdict(ErrorRule()).items()}
    values = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        if key not in names:
            raise BadValue(f"--error-rule {text}: unknown field {key!r} (fields: {', '.join(names)})")
        if key == "infraction":
            if value not in ("0", "1"):
                raise BadValue(f"--error-rule {text}: infraction must be 0 or 1, got {value!r}")
            values[key] = value == "1"
            continue
        try:
            values[key] = float(value)
        except ValueError:
            raise BadValue(f"--error-rule {text}: {key} must be a number, got {value!r}") from None
        if not math.isfinite(values[key]) or values[key] < 0 or (key == "target_share" and values[key] > 1):
            raise BadValue(f"--error-rule {text}: {key} must be non-negative" + (" and at most 1"
                                                                                 if key == "target_share" else ""))
    return ErrorRule(**values)


def rule_parts(rule: ErrorRule, facts, proposal: Proposal) -> str:
    """The parts of `rule` that a proposal fires at a frame, computed as pd-mine's deviations are ("" for none)."""
    import pyarrow as pa

    from promptdrive.datasets.mined import deviations

    own = np.array([[proposal.steer, proposal.throttle, proposal.brake]], np.float32)
    pid = np.array([[proposal.pid_steer, proposal.pid_throttle, proposal.pid_brake]], np.float32)
    dev = deviations(np.array([proposal.waypoints], np.float32), own, pid, np.array([facts.waypoints], np.float32),
                     np.array([[facts.steer, facts.throttle, facts.brake]], np.float32))
    return rule.flag(pa.table(dev))[1][0]


@dataclass
class MinedFrame:
    """One mined frame: its error label, the rule's parts that fired, the proposal and the deviations."""

    error: bool
    fired: str
    proposal: Proposal
    deviations: dict

    def columns(self) -> dict:
        """The corpus row's error-data columns (datasets/format.py PROPOSAL, DEVIATIONS)."""
        p = self.proposal
        return {"error": int(self.error), "error_rule": self.fired,
                "proposal": {"waypoints": p.waypoints, "steer": p.steer, "throttle": p.throttle, "brake": p.brake,
                             "pid_steer": p.pid_steer, "pid_throttle": p.pid_throttle, "pid_brake": p.pid_brake,
                             "uncertainty": p.uncertainty},
                "deviations": self.deviations}


class ErrorData:
    """The mined folders of a build, flagged by one rule, looked up by sample id."""

    def __init__(self, folders: list[Path], rule: ErrorRule):
        import pyarrow as pa

        self.folders = [Path(f) for f in folders]
        self.rule = rule
        metas, tables = [], []
        for folder in self.folders:
            meta, table = read_mined(folder)
            metas.append(meta)
            tables.append(table)
        self.sources = [{"folder": str(f), "split": m.get("split"), "rows": m.get("rows"),
                         "checkpoint": m.get("checkpoint"), "checkpoint_sha256": m.get("checkpoint_sha256"),
                         "corpus": m.get("corpus"), "corpus_info_sha256": m.get("corpus_info_sha256")}
                        for f, m in zip(self.folders, metas)]
        table = pa.concat_tables(tables) if tables else None
        ids = [] if table is None else table.column("sample_id").to_pylist()
        if len(set(ids)) != len(ids):
            raise PromptDriveError(f"--errors {', '.join(map(str, self.folders))}: a sample id is mined twice "
                                   "(give each split's mined folder once)")
        self.index = {sid: i for i, sid in enumerate(ids)}
        if table is None:
            return
        self.error, self.fired = rule.flag(table)  # a target share is of all mined frames together
        col = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names
               if c not in ("sample_id", "waypoints")}
        self.col = col
        self.waypoints = np.asarray(table.column("waypoints").to_pylist(), dtype=np.float32).reshape(-1, 4, 2)

    def content_hash(self) -> str:
        """What the rows made from this data depend on: the mined tables' bytes and the rule."""
        from promptdrive.common.hashing import sha256_of
        from promptdrive.datasets.mined import MINED_FILE

        h = {str(f): sha256_of(f / MINED_FILE) for f in self.folders}
        return hashlib.sha256(json.dumps({"mined": sorted(h.values()), "rule": self.rule.to_dict()},
                                         sort_keys=True).encode()).hexdigest()

    def __len__(self) -> int:
        return len(self.index)

    def counts(self) -> dict:
        flagged = int(np.sum(self.error)) if len(self) else 0
        return {"mined": len(self), "error": flagged,
                "error_share": round(flagged / len(self), 4) if len(self) else 0.0}

    def frame(self, sample_id: str) -> MinedFrame | None:
        i = self.index.get(sample_id)
        if i is None:
            return None
        c = self.col
        proposal = Proposal.of(self.waypoints[i].tolist(), c["steer"][i], c["throttle"][i], c["brake"][i],
                               c["pid_steer"][i], c["pid_throttle"][i], c["pid_brake"][i], c["uncertainty"][i])
        deviations = {k: float(np.float32(c[k][i])) for k in _DEVIATIONS}
        deviations["waypoint_l2"] = [float(np.float32(c[f"waypoint_l2_{h:.1f}s"][i])) for h in HORIZONS]
        return MinedFrame(bool(self.error[i]), self.fired[i], proposal, deviations)


