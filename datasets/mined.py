"""The mined folder's format and the error rule, in one place (docs/mining.md): what pd-mine writes and what a
corpus build reads to make tasks 2 and 3. Nothing here imports a simulator, torch or the descriptor.

A mined folder holds `mined.parquet` (one row per frame: the driver's waypoints, its own controls, the controls
the waypoint controller makes of its waypoints, its uncertainty, and the deviations from the expert) and `mined.json`
(what it was mined from).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from promptdrive.common.definitions import HORIZONS, disagreement
from promptdrive.common.errors import PromptDriveError
from promptdrive.common.hashing import sha256_of

MINED_FILE = "mined.parquet"
MINED_INFO = "mined.json"
MINED_FORMAT = "promptdrive-mined"
MINED_VERSION = 1

_F32 = pa.float32()
DEVIATION_COLUMNS = ("waypoint_l1", *(f"waypoint_l2_{h:.1f}s" for h in HORIZONS), "d_steer", "d_throttle", "d_brake",
                     "pid_disagreement")
# One row per frame: the driver's waypoints (ego frame, m) and own controls, the PID's controls of its waypoints, its
# uncertainty, the deviations from the expert's labels (deviations()); closed-loop data adds before_infraction.
MINED_SCHEMA = pa.schema([
    ("sample_id", pa.string()), ("waypoints", pa.list_(pa.list_(_F32, 2), 4)),
    *((c, _F32) for c in ("steer", "throttle", "brake", "pid_steer", "pid_throttle", "pid_brake", "uncertainty")),
    *((c, _F32) for c in DEVIATION_COLUMNS),
])
CLOSED_LOOP_SCHEMA = MINED_SCHEMA.append(pa.field("before_infraction", pa.bool_()))
# What every mined.json holds (more keys are allowed: the offline or closed-loop run's own settings).
INFO_KEYS = ("format", "version", "kind", "rows", "split", "checkpoint", "checkpoint_sha256", "corpus",
             "corpus_info_sha256")
KINDS = ("offline", "closed-loop")


@dataclass(frozen=True)
class ErrorRule:
    """Which frames are the base model's errors. Default after Roach's expert-disagreement rule: the pedals differ by
    more than `pedal` in |Δthrottle| + |Δbrake|, or the steer by more than `steer`, or the 2 s waypoint by more than
    `waypoint_m`; in closed-loop data (evaluator/dagger.py), also a frame just before an infraction. With
    `target_share`, the thresholds are ignored and the frames with the largest deviations (the sum of each deviation
    over its threshold) are flagged until that share is reached."""

    pedal: float = 0.2
    steer: float = 0.1
    waypoint_m: float = 1.0  # [m] L2 of the 2 s waypoint
    target_share: float | None = None
    infraction: bool = True  # closed-loop data: a frame shortly before an infraction is an error (its column)

    def to_dict(self) -> dict:
        return asdict(self)

    def scores(self, table: pa.Table) -> dict[str, np.ndarray]:
        """Each deviation over its threshold (> 1: that part of the rule fires)."""
        d = {c: table.column(c).to_numpy(zero_copy_only=False) for c in
             ("d_throttle", "d_brake", "d_steer", "waypoint_l2_2.0s")}
        out = {"pedal": (d["d_throttle"] + d["d_brake"]) / self.pedal, "steer": d["d_steer"] / self.steer,
               "waypoint": d["waypoint_l2_2.0s"] / self.waypoint_m}
        if self.infraction and "before_infraction" in table.column_names:
            out["infraction"] = 2.0 * table.column("before_infraction").to_numpy(zero_copy_only=False)
        return out

    def flag(self, table: pa.Table) -> tuple[np.ndarray, list[str]]:
        """(error per row, the parts of the rule that fired, comma-separated, "" for none)."""
        s = self.scores(table)
        if self.target_share is not None:
            total = sum(s.values())
            k = int(round(self.target_share * len(total)))
            error = np.zeros(len(total), dtype=bool)
            error[np.argsort(-total, kind="stable")[:k]] = True
        else:
            error = np.any([v > 1.0 for v in s.values()], axis=0)
        # An error names the parts over their thresholds; one the share mode flagged with none over, its largest.
        fired = [(",".join(name for name, v in s.items() if v[i] > 1.0) or max(s, key=lambda n: s[n][i]))
                 if error[i] else "" for i in range(len(error))]
        return error, fired


def deviations(waypoints: np.ndarray, controls: np.ndarray, pid: np.ndarray, truth_waypoints: np.ndarray,
               truth_controls: np.ndarray) -> dict[str, np.ndarray]:
    """Per row: the waypoint L1 and the L2 per horizon against the expert's, |Δsteer|, |Δthrottle|, |Δbrake| of
    the driver's own controls against the expert's, and how far its controls are from the PID's of its waypoints."""
    l2 = np.linalg.norm(waypoints - truth_waypoints, axis=-1)  # (B, 4)
    d = np.abs(controls - truth_controls)
    out = {"waypoint_l1": np.abs(waypoints - truth_waypoints).mean((1, 2))}
    out.update({f"waypoint_l2_{h:.1f}s": l2[:, k] for k, h in enumerate(HORIZONS)})
    out.update(d_steer=d[:, 0], d_throttle=d[:, 1], d_brake=d[:, 2],
               pid_disagreement=disagreement(controls, pid))
    return out


def mined_rows(sample_ids: list[str], waypoints: np.ndarray, own: np.ndarray, pid: np.ndarray,
               uncertainty: np.ndarray, truth_waypoints: np.ndarray, truth_controls: np.ndarray,
               before_infraction: list[bool] | None = None) -> pa.Table:
    """Mined rows of MINED_SCHEMA (CLOSED_LOOP_SCHEMA with `before_infraction`): waypoints (N, 4, 2), own, pid and
    truth_controls (N, 3), float32."""
    dev = deviations(waypoints, own, pid, truth_waypoints, truth_controls)
    columns = {"sample_id": list(sample_ids), "waypoints": np.asarray(waypoints, np.float32).tolist(),
               "steer": own[:, 0], "throttle": own[:, 1], "brake": own[:, 2],
               "pid_steer": pid[:, 0], "pid_throttle": pid[:, 1], "pid_brake": pid[:, 2],
               "uncertainty": np.asarray(uncertainty, np.float32), **dev}
    if before_infraction is None:
        return pa.table(columns, schema=MINED_SCHEMA)
    return pa.table({**columns, "before_infraction": before_infraction}, schema=CLOSED_LOOP_SCHEMA)


def write_mined(folder: Path, table: pa.Table, info: dict) -> None:
    """mined.parquet, then mined.json (which marks the folder complete), each atomically; refuses (a bug) a table
    or an info that is not of the format."""
    from promptdrive.common.outputs import atomic_path, write_json_atomic

    if table.schema not in (MINED_SCHEMA, CLOSED_LOOP_SCHEMA):
        raise ValueError(f"mined rows of schema {table.schema}, expected datasets/mined.py MINED_SCHEMA")
    info = {"format": MINED_FORMAT, "version": MINED_VERSION, **info, "rows": table.num_rows}
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        raise ValueError(f"{MINED_INFO} without {', '.join(missing)}")
    if info["kind"] not in KINDS:
        raise ValueError(f"{MINED_INFO} of kind {info['kind']!r}, expected one of {', '.join(KINDS)}")
    with atomic_path(Path(folder) / MINED_FILE) as tmp:
        pq.write_table(table, tmp)
        info["sha256"] = sha256_of(tmp)  # what read_mined checks the rows against
    write_json_atomic(Path(folder) / MINED_INFO, info)


def read_mined(folder: Path) -> tuple[dict, pa.Table]:
    """mined.json and mined.parquet of a pd-mine --out folder; PromptDriveError naming what is wrong."""
    try:
        meta = json.loads((Path(folder) / MINED_INFO).read_text())
    except (OSError, ValueError):
        meta = None
    if not isinstance(meta, dict) or meta.get("format") != MINED_FORMAT:
        raise PromptDriveError(f"{folder}: not a pd-mine folder (no {MINED_INFO} of format {MINED_FORMAT})")
    if int(meta.get("version", -1)) != MINED_VERSION:
        raise PromptDriveError(f"{folder}: mined format version {meta.get('version')}, this code reads "
                               f"{MINED_VERSION}")
    path = Path(folder) / MINED_FILE
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as e:
        raise PromptDriveError(f"{path}: unreadable mined rows ({e})") from None
    missing = [f.name for f in MINED_SCHEMA if table.schema.get_field_index(f.name) < 0]
    wrong = [f"{f.name} ({table.schema.field(f.name).type}, expected {f.type})" for f in MINED_SCHEMA
             if f.name not in missing and table.schema.field(f.name).type != f.type]
    if missing or wrong:
        raise PromptDriveError(f"{path}: not of the mined format (" + "; ".join(
            ([f"missing column {', '.join(missing)}"] if missing else []) + [f"column {w}" for w in wrong]) + ")")
    if table.num_rows != meta.get("rows"):
        raise PromptDriveError(f"{path}: holds {table.num_rows} rows, {MINED_INFO} records {meta.get('rows')} "
                               "(cut or replaced): mine again")
    if "sha256" in meta and sha256_of(path) != meta["sha256"]:  # mined.json of before the hash: rows checked only
        raise PromptDriveError(f"{path}: its sha256 differs from {MINED_INFO}'s (damaged or edited): mine again")
    return meta, table
