"""The corpus format, in one place: version, paths, the Arrow schema, info.json, the dataset card, the shard
writer and the split rule. Nothing here imports a simulator, torch or the descriptor.

A corpus folder:
    info.json                        CorpusInfo: version, counts, splits, fields, features, templates, source, shards,
                                     the sensors' geometry and the command vocabulary
    README.md                        the dataset card, with the Hugging Face YAML header
    data/{split}-{index:05d}.parquet shards of at most ~256 MB, zstd, a row group per ROW_GROUP_ROWS rows
"""

from __future__ import annotations

import json
import os
import warnings
import zlib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import NamedTuple

import pyarrow as pa
import pyarrow.parquet as pq
from promptdrive.common.outputs import temporary_name
from promptdrive.common.errors import PromptDriveError
from promptdrive.common import storage
from promptdrive.common.hashing import sha256_of

# MAJOR.MINOR (docs/corpus.md): a major changes the rows, a minor only adds info.json fields.
# 2.0: driving language v2 (no label in the prompt, reasons from the action), BEV optional.
# 2.1: info.json records the sensors' calibration, the BEV grid and the command vocabulary; the rows are 2.0's.
# 3.0: tasks 2 and 3 from the base model's error data: a frame may have several rows (one per task; sample_id is
#      the frame's, (sample_id, task) the row's); `uncertainty` became `error`, with `error_rule`, `proposal` and
#      `deviations` beside it.
CORPUS_VERSION = "4.2"
CORPUS_FORMAT = "promptdrive-corpus"  # info.json's "format": what marks a folder as a corpus
INFO_FILE = "info.json"
CARD_FILE = "README.md"
SHARD_PATH = "data/{split}-{index:05d}.parquet"
SPLITS = ("train", "validation", "test")
MAX_SHARD_BYTES = 256 * 2**20
ROW_GROUP_ROWS = 256
TASKS = {1: "drive", 2: "re-query", 3: "correction"}
# Splits by town and route, never by frame: every frame of a route lands in the same split.
SPLIT_RULE = "test: towns in test_towns; otherwise crc32(town/route) % 100 < 10 -> validation, else train"

_F32 = pa.float32()
_XY = pa.list_(_F32, 2)
OBJECT = pa.struct([("id", pa.string()), ("cls", pa.string()), ("relation", pa.string()), ("x", _F32), ("y", _F32),
                    ("distance", _F32), ("speed", _F32), ("closing_ttc", _F32), ("why", pa.string()),
                    ("bearing", pa.string()), ("motion", pa.string()), ("heading", _F32)])
FACTS = pa.struct([
    ("speed", _F32), ("accel", _F32), ("speed_limit", _F32), ("command", pa.string()), ("target_x", _F32),
    ("target_y", _F32), ("target_distance", _F32), ("objects", pa.list_(OBJECT)), ("traffic_light", pa.string()),
    ("traffic_light_distance", _F32), ("stop_sign_distance", _F32), ("in_junction", pa.bool_()),
    ("lane_index", pa.int8()), ("lane_count", pa.int8()), ("lead_id", pa.string()), ("lead_gap", _F32),
    ("lead_relative_speed", _F32), ("lead_ttc", _F32), ("hazards", pa.list_(pa.string())), ("weather", pa.string()),
    ("prev_steer", _F32), ("prev_throttle", _F32), ("prev_brake", _F32), ("target_speed", _F32),
    ("action", pa.string()), ("cause", pa.string()), ("cause_id", pa.string()), ("goal_distance", _F32),
    ("reason", pa.string()),
])
PROPOSAL = pa.struct([
    ("waypoints", pa.list_(_XY, 4)),  # ego frame [m], 0.5 s apart
    ("steer", _F32), ("throttle", _F32), ("brake", _F32),  # its own control head
    ("pid_steer", _F32), ("pid_throttle", _F32), ("pid_brake", _F32),  # the waypoint controller of its waypoints
    ("uncertainty", _F32),  # its uncertainty head, sigmoid
])
DEVIATIONS = pa.struct([
    ("waypoint_l1", _F32),  # [m] mean |delta| of the waypoints against the expert's
    ("waypoint_l2", pa.list_(_F32, 4)),  # [m] L2 error per waypoint (0.5, 1.0, 1.5, 2.0 s)
    ("d_steer", _F32), ("d_throttle", _F32), ("d_brake", _F32),  # |delta| of its own controls against the expert's
    ("pid_disagreement", _F32),  # sum |own controls - PID controls| (the re-query signal)
])
# pd-describe --instructions (descriptor/instructions.py): the instruction in force at the frame, null elsewhere.
INSTRUCTION = pa.struct([
    ("text", pa.string()), ("kind", pa.string()), ("action", pa.string()), ("wording", pa.int8()),
    ("issued_frame", pa.int32()), ("episode", pa.int16()), ("compliance", pa.string()), ("reason", pa.string()),
])
SCHEMA = pa.schema([
    ("sample_id", pa.string()), ("run", pa.string()), ("route", pa.int32()), ("town", pa.string()),
    ("frame", pa.int32()), ("log_time_ns", pa.int64()),
    ("log", pa.string()),  # the frame's MCAP log, relative to source_run; its messages at log_time_ns are the frame
    ("split", pa.string()), ("task", pa.int8()),
    ("weather", pa.string()),
    ("perturbed", pa.bool_()),  # recovery data: inside a perturbation episode (the applied control was not the label)
    # The camera as Hugging Face's Image struct: JPEG bytes (path unused).
    ("camera", pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
    ("lidar_range_cm", pa.binary()),  # (beams, azimuths) uint16 little-endian cm, 0 = no return (info.json sensors)
    ("lidar_bev", pa.binary()),  # (2, rows, cols) uint8 BEV on info.json's bev_grid (TransFuser's); null unless --bev
    ("speed", _F32), ("accel", _F32), ("yaw_rate", _F32), ("x", _F32), ("y", _F32), ("yaw", _F32),
    ("latitude", pa.float64()), ("longitude", pa.float64()), ("speed_limit", _F32), ("target_speed", _F32),
    ("command", pa.string()), ("far_target", _XY),
    ("route_ahead", pa.list_(_XY)),  # the next dense route points (1 m apart, up to 30), ego frame [m]
    ("waypoints", pa.list_(_XY, 4)),  # 4 future positions at 0.5 s, ego frame [m]
    ("waypoints_valid", pa.int8()),  # how many waypoints lie before the route's end (the rest hold its last pose)
    ("steer", _F32), ("throttle", _F32), ("brake", _F32),  # the expert's controls at this frame (the label)
    ("prev_steer", _F32), ("prev_throttle", _F32), ("prev_brake", _F32),  # the control of the previous tick
    ("facts", FACTS),
    ("system", pa.string()), ("prompt", pa.string()), ("target", pa.string()),
    ("template_ids", pa.string()),  # "system@2,prompt@2,target@2"
    ("template_hash", pa.string()),  # sha256 over the three templates' sources
    # The base driving model's error data (pd-mine), null where the frame was not mined; a frame's rows share it.
    ("error", pa.int8()),  # the uncertainty label: 1 = the base model erred at this frame (the error rule), 0 = not
    ("error_rule", pa.string()),  # the parts of the rule that fired ("pedal,steer"), "" for none
    ("proposal", PROPOSAL),  # what the base model proposed at this frame
    ("deviations", DEVIATIONS),  # how far the proposal is from the expert
    ("instruction", INSTRUCTION),  # 4.1: the instruction in force (pd-describe --instructions), null elsewhere
    ("stood_s", _F32),  # 4.2: [s] how long the ego had stood still at this frame (0 while it moves)
])
# Columns a newer minor added: a corpus of an older minor of the same major lacks them, and its rows read as if
# they were null.
MINOR_COLUMNS = {"instruction": "4.1", "stood_s": "4.2"}


class ColumnDoc(NamedTuple):
    """What a column holds, beyond its dtype (SCHEMA's): "" where a part does not apply."""

    shape: str
    units: str
    frame: str
    meaning: str


_EGO = "ego (x forward, y left)"
_WORLD = "the town's world (x east, y north)"
_CTRL = "[-1, 1], + = left (CARLA's is −)"
# Every SCHEMA column and struct field, in one place: the card's Columns section is written from it and
# tests/test_card.py checks it covers SCHEMA. Struct fields are `column.field` (a list of structs: its items').
COLUMN_DOCS: dict[str, ColumnDoc] = {
    "sample_id": ColumnDoc("", "", "", "the frame's id `run/route/frame` (zero-padded), stable across rebuilds; a "
                           "frame's rows share it, (sample_id, task) identifies a row"),
    "run": ColumnDoc("", "", "", "the source run's name"),
    "route": ColumnDoc("", "", "", "the route's number in the run"),
    "town": ColumnDoc("", "", "", "the town the route was driven in (whose world frame `x`, `y` are in)"),
    "frame": ColumnDoc("", "", "", "the frame's number in its route (frames at the run's record rate, 2 Hz by "
                       "default)"),
    "log_time_ns": ColumnDoc("", "ns", "MCAP log time", "the log time of the frame's messages in `log`: the two "
                             "join a row back to its MCAP messages"),
    "log": ColumnDoc("", "", "", "the frame's MCAP log, relative to info.json's `source_run`"),
    "split": ColumnDoc("", "", "", "train, validation or test (the split rule: every frame of a route in one)"),
    "task": ColumnDoc("", "", "", "1 drive, 2 re-query, 3 correction"),
    "weather": ColumnDoc("", "", "", "the weather and lighting preset"),
    "perturbed": ColumnDoc("", "", "", "recovery data (pd-collect --perturb): the frame lies inside a perturbation "
                           "episode: the car applied a perturbed control, not its label; the labels are the "
                           "expert's from the state reached"),
    "camera": ColumnDoc("(image_height, image_width, 3) JPEG (info.json `sensors.camera`)", "px",
                        "the views' optical frames, side by side", "Hugging Face's Image struct: {bytes: the JPEG, "
                        "path: null}; null without a camera"),
    "lidar_range_cm": ColumnDoc("(beams, azimuths) uint16 **little-endian**, row-major (info.json `sensors.lidar`)",
                                "cm, 0 = no return", "LiDAR: row 0 the lowest beam, column j at −180° + (j + ½)·360°/"
                                "azimuths counter-clockwise from forward", "the range along each beam; "
                                "`codecs.range_image(bytes, LidarSpec.from_calibration(info['sensors']['lidar']))`"),
    "lidar_bev": ColumnDoc("(2, rows, cols) uint8 (no byte order), row-major (info.json `bev_grid`)",
                           "points per cell, clipped at `bev_grid.clip`", "ego BEV: row 0 the far end (x just under "
                           "ahead_m), the last row at the ego; column 0 the left edge (y = +side_m)", "TransFuser's "
                           "BEV: channel 0 points at z ≤ split_height, channel 1 above; null unless built with --bev"),
    "speed": ColumnDoc("", "m/s", "", "the ego's speed"),
    "accel": ColumnDoc("", "m/s²", "", "the ego's acceleration"),
    "yaw_rate": ColumnDoc("", "rad/s", "", "the ego's yaw rate, + = turning left"),
    "x": ColumnDoc("", "m", _WORLD, "the ego's position"),
    "y": ColumnDoc("", "m", _WORLD, "the ego's position"),
    "yaw": ColumnDoc("", "rad", _WORLD, "the ego's heading, counter-clockwise from +x"),
    "latitude": ColumnDoc("", "deg", "GPS-like, on the town's local tangent plane", "the ego's position"),
    "longitude": ColumnDoc("", "deg", "GPS-like, on the town's local tangent plane", "the ego's position"),
    "speed_limit": ColumnDoc("", "m/s", "", "the lane's speed limit"),
    "target_speed": ColumnDoc("", "m/s", "", "the expert's target speed"),
    "command": ColumnDoc("", "", "", "the high-level command's name (info.json `commands`: CARLA's RoadOption)"),
    "far_target": ColumnDoc("(x, y)", "m", _EGO, "the route's next far target point"),
    "route_ahead": ColumnDoc("(n ≤ 30, 2)", "m", _EGO, "the next dense route points, 1 m apart"),
    "waypoints": ColumnDoc("(4, 2)", "m", _EGO + " of this frame", "the ego's own future centre positions at 0.5, "
                           "1.0, 1.5, 2.0 s (the label)"),
    "waypoints_valid": ColumnDoc("", "", "", "how many waypoints lie before the route's end (the rest hold its last "
                                 "pose)"),
    "steer": ColumnDoc("", _CTRL, "", "the expert's steer at this frame (the label)"),
    "throttle": ColumnDoc("", "[0, 1]", "", "the expert's throttle at this frame (the label)"),
    "brake": ColumnDoc("", "[0, 1]", "", "the expert's brake at this frame (the label)"),
    "prev_steer": ColumnDoc("", _CTRL, "", "the steer applied at the previous 20 Hz tick (0 at the first)"),
    "prev_throttle": ColumnDoc("", "[0, 1]", "", "the throttle applied at the previous tick"),
    "prev_brake": ColumnDoc("", "[0, 1]", "", "the brake applied at the previous tick"),
    "stood_s": ColumnDoc("", "s", "", "how long the ego had stood still (under 0.1 m/s) at this frame, 0 while it "
                         "moves; self status (common.definitions.StandingClock), never a label; null in corpora "
                         "older than 4.2"),
    "facts": ColumnDoc("", "", "", "what the templates read (its fields below)"),
    "system": ColumnDoc("", "", "", "the system text"),
    "prompt": ColumnDoc("", "", "", "the prompt, `<mm_tokens>` where the sensor tokens go"),
    "target": ColumnDoc("", "", "", "the answer to learn"),
    "template_ids": ColumnDoc("", "", "", "the system, prompt and target templates, `name@version` each"),
    "template_hash": ColumnDoc("", "", "", "sha256 (hex) over the three templates' sources"),
    "error": ColumnDoc("", "", "", "1 = the base model erred at this frame (the error rule), 0 = not; null where "
                       "the frame was not mined (tasks 2, 3: a frame's rows share it)"),
    "error_rule": ColumnDoc("", "", "", "the parts of the error rule that fired (`pedal`, `steer`, `waypoint`, "
                            "comma-separated), \"\" for none; null where not mined"),
    "proposal": ColumnDoc("", "", "", "what the base model proposed at this frame (its fields below); null where "
                          "not mined"),
    "deviations": ColumnDoc("", "", "", "how far the proposal is from the expert (its fields below); null where not "
                            "mined"),
    # facts
    "facts.speed": ColumnDoc("", "m/s", "", "as `speed`"),
    "facts.accel": ColumnDoc("", "m/s²", "", "as `accel`"),
    "facts.speed_limit": ColumnDoc("", "m/s", "", "as `speed_limit`"),
    "facts.command": ColumnDoc("", "", "", "as `command`"),
    "facts.target_x": ColumnDoc("", "m", _EGO, "the far target point's x (as `far_target`)"),
    "facts.target_y": ColumnDoc("", "m", _EGO, "the far target point's y"),
    "facts.target_distance": ColumnDoc("", "m", "", "the distance to the far target point"),
    "facts.objects": ColumnDoc("(n,)", "", "", "the objects that matter, nearest first (their fields below)"),
    "facts.objects.id": ColumnDoc("", "", "", "the actor's id in the log"),
    "facts.objects.cls": ColumnDoc("", "", "", "car, truck, bus, bicycle, motorcycle, pedestrian"),
    "facts.objects.relation": ColumnDoc("", "", "", "its lane relation: same_lane, left, right, opposite, crossing, "
                                        "sidewalk, other"),
    "facts.objects.x": ColumnDoc("", "m", _EGO, "its centre"),
    "facts.objects.y": ColumnDoc("", "m", _EGO, "its centre"),
    "facts.objects.distance": ColumnDoc("", "m", "", "centre to centre, straight line"),
    "facts.objects.speed": ColumnDoc("", "m/s", "", "its own speed"),
    "facts.objects.closing_ttc": ColumnDoc("", "s", "", "time until it reaches the ego at the closing speed; null "
                                           "unless closing"),
    "facts.objects.why": ColumnDoc("", "", "", "why it is described: lead, blocker, nearest_in_lane, pedestrian, "
                                   "collision_course"),
    "facts.objects.bearing": ColumnDoc("", "", _EGO, "the 45° sector it is in: ahead, front-left, left, rear-left, "
                                       "behind, rear-right, right, front-right"),
    "facts.objects.motion": ColumnDoc("", "", "", "stopped (< 0.3 m/s), same_direction, opposite_direction, "
                                      "leftward, rightward"),
    "facts.objects.heading": ColumnDoc("", "deg", _EGO, "its heading relative to the ego's, (−180, 180], + = left"),
    "facts.traffic_light": ColumnDoc("", "", "", "red, yellow, green: the light ahead within 50 m; null without"),
    "facts.traffic_light_distance": ColumnDoc("", "m", "", "front bumper to its stop line"),
    "facts.stop_sign_distance": ColumnDoc("", "m", "", "front bumper to its stop line; null without"),
    "facts.in_junction": ColumnDoc("", "", "", "whether the ego is in a junction"),
    "facts.lane_index": ColumnDoc("", "", "", "0 = the rightmost lane (the text counts from 1: lane 1 = rightmost)"),
    "facts.lane_count": ColumnDoc("", "", "", "how many lanes `lane_index` counts (the text's \"lane 1 of N\")"),
    "facts.lead_id": ColumnDoc("", "", "", "the lead vehicle's id; null without"),
    "facts.lead_gap": ColumnDoc("", "m", "", "bumper to bumper along the route (a column only, not in the text)"),
    "facts.lead_relative_speed": ColumnDoc("", "m/s", "", "the lead's speed minus the ego's"),
    "facts.lead_ttc": ColumnDoc("", "s", "", "time to contact with the lead; null unless closing"),
    "facts.hazards": ColumnDoc("(n,)", "", "", "vehicle, pedestrian, red_light, stop_sign"),
    "facts.weather": ColumnDoc("", "", "", "as `weather`"),
    "facts.prev_steer": ColumnDoc("", _CTRL, "", "as `prev_steer`"),
    "facts.prev_throttle": ColumnDoc("", "[0, 1]", "", "as `prev_throttle`"),
    "facts.prev_brake": ColumnDoc("", "[0, 1]", "", "as `prev_brake`"),
    "facts.target_speed": ColumnDoc("", "m/s", "", "as `target_speed`"),
    "facts.action": ColumnDoc("", "", "", "what the label's controls do: hold, brake, coast, accelerate, keep"),
    "facts.cause": ColumnDoc("", "", "", "what bounds the expert's speed: lane, turn_left, turn_right, red_light, "
                             "yellow_light, stop_sign, follow, yield, goal, overtake"),
    "facts.cause_id": ColumnDoc("", "", "", "the object the cause is about (follow, yield); null without"),
    "facts.goal_distance": ColumnDoc("", "m", "", "front bumper to the route's end, when the goal is the cause"),
    "facts.reason": ColumnDoc("", "", "", "`action:cause`, e.g. `brake:red_light`"),
    # proposal (pd-mine)
    "proposal.waypoints": ColumnDoc("(4, 2)", "m", _EGO, "its waypoints at 0.5, 1.0, 1.5, 2.0 s"),
    "proposal.steer": ColumnDoc("", _CTRL, "", "its own control head"),
    "proposal.throttle": ColumnDoc("", "[0, 1]", "", "its own control head"),
    "proposal.brake": ColumnDoc("", "[0, 1]", "", "its own control head"),
    "proposal.pid_steer": ColumnDoc("", _CTRL, "", "the waypoint controller of its waypoints"),
    "proposal.pid_throttle": ColumnDoc("", "[0, 1]", "", "the waypoint controller of its waypoints"),
    "proposal.pid_brake": ColumnDoc("", "[0, 1]", "", "the waypoint controller of its waypoints"),
    "proposal.uncertainty": ColumnDoc("", "[0, 1]", "", "its uncertainty head (sigmoid)"),
    # deviations (pd-mine)
    "deviations.waypoint_l1": ColumnDoc("", "m", _EGO, "mean |Δ| of its waypoints against the expert's"),
    "deviations.waypoint_l2": ColumnDoc("(4,)", "m", _EGO, "L2 error per waypoint (0.5, 1.0, 1.5, 2.0 s)"),
    "deviations.d_steer": ColumnDoc("", "", "", "|Δ| of its own steer against the expert's"),
    "deviations.d_throttle": ColumnDoc("", "", "", "|Δ| of its own throttle against the expert's"),
    "deviations.d_brake": ColumnDoc("", "", "", "|Δ| of its own brake against the expert's"),
    "deviations.pid_disagreement": ColumnDoc("", "", "", "Σ |own controls − PID controls| (the re-query signal)"),
    "instruction": ColumnDoc("", "", "", "pd-describe --instructions: what a person in the car said that is in force "
                             "at this frame (from when it was said until the car is past where it applies); the "
                             "prompt ends with it and the target with the answer; null elsewhere"),
    "instruction.text": ColumnDoc("", "", "", "the words said (prompts/instruction.j2), as the prompt gives them"),
    "instruction.kind": ColumnDoc("", "", "", "navigation (a turn, straight on or a lane change the route makes), "
                                  "notice (a scenario event ahead) or misleading (one that cannot be followed)"),
    "instruction.action": ColumnDoc("", "", "", "left, right, straight, change_lane_left, change_lane_right, or "
                                    "the scenario event's kind (notice)"),
    "instruction.wording": ColumnDoc("", "", "", "which of the template's wordings said it"),
    "instruction.issued_frame": ColumnDoc("", "", "", "the frame it was said at (this route's `frame`)"),
    "instruction.episode": ColumnDoc("", "", "", "its number among the route's instruction episodes"),
    "instruction.compliance": ColumnDoc("", "", "", "follow, or decline (a misleading one: the expert drives on "
                                        "along its route)"),
    "instruction.reason": ColumnDoc("", "", "", "why it is declined; \"\" where it is followed"),
}


class CorpusVersionError(PromptDriveError):
    """A corpus written by another format version."""


class NotACorpus(PromptDriveError):
    """A folder without a readable info.json."""


def features_of(schema: pa.Schema = SCHEMA) -> dict:
    """Hugging Face `datasets` features (its JSON form) for the schema: the camera decodes as an Image."""
    def feat(t: pa.DataType) -> dict:
        if pa.types.is_struct(t):
            return {t.field(i).name: feat(t.field(i).type) for i in range(t.num_fields)}
        if pa.types.is_fixed_size_list(t):
            return {"feature": feat(t.value_type), "length": t.list_size, "_type": "List"}
        if pa.types.is_list(t):
            return {"feature": feat(t.value_type), "_type": "List"}
        name = {"float": "float32", "double": "float64", "bool": "bool"}.get(str(t), str(t))
        return {"dtype": name, "_type": "Value"}

    out = {f.name: feat(f.type) for f in schema}
    out["camera"] = {"_type": "Image"}
    return out


def schema_with_features() -> pa.Schema:
    return SCHEMA.with_metadata({b"huggingface": json.dumps({"info": {"features": features_of()}}).encode()})


def split_of(town: str, route: int, test_towns: tuple[str, ...] = ()) -> str:
    """The split of a route (see SPLIT_RULE): stable, and the same for every frame of the route."""
    if town in test_towns:
        return "test"
    return "validation" if zlib.crc32(f"{town}/{route}".encode()) % 100 < 10 else "train"


@dataclass
class CorpusInfo:
    format: str = CORPUS_FORMAT
    version: str = CORPUS_VERSION
    counts: dict = field(default_factory=dict)  # split -> rows
    task_counts: dict = field(default_factory=dict)  # task id -> rows
    split_rule: str = SPLIT_RULE
    test_towns: list = field(default_factory=list)
    fields: list = field(default_factory=lambda: SCHEMA.names)
    features: dict = field(default_factory=features_of)
    templates: dict = field(default_factory=dict)  # name -> {"id", "version", "sha256"}
    source_run: str = ""
    source_config_hash: str = ""
    bev: bool = False  # whether lidar_bev is filled (pd-describe --bev)
    cruise_keep: float = 1.0  # share of repetitive cruising frames kept (pd-describe --cruise-keep)
    cruise_seed: int = 0  # the seed of that down-sampling
    cruise_dropped: int = 0  # cruising frames left out
    perturbed: str = "keep"  # 4.0: the frames inside perturbation episodes kept or dropped (pd-describe --perturbed)
    perturbed_frames: int = 0  # 4.0: such frames in the logs described
    skipped_logs: list = field(default_factory=list)  # [{"path", "problem"}]
    shards: list = field(default_factory=list)  # [{"path", "split", "rows", "bytes", "sha256"}]
    # 2.1: what decoding the rows needs (None in a 2.0 corpus). The logs' calibration as their promptdrive.sensors
    # record holds it ({"camera": ..., "lidar": ...}; {} without sensors), the grid lidar_bev is (or the trainer
    # makes it) on, and the command vocabulary: id (a string, as JSON keys are) -> name.
    sensors: dict | None = None
    bev_grid: dict | None = None
    commands: dict | None = None
    # 3.0: the tasks built and how (descriptor/tasks.py TaskMix), and the error data they came from: the rule, the
    # pd-mine folders (checkpoint and its hash, corpus, split), the mined frames and error frames of this corpus,
    # and its error rows (tasks 2, 3 of error frames) and keep rows (task 3 of non-error frames). None: task 1 only.
    tasks: dict | None = None
    error_data: dict | None = None
    # 3.1: the waypoint horizon of the `waypoints` labels, {"count": 4, "dt": 0.5} (None before: the same).
    waypoints: dict | None = None
    # 4.1: pd-describe --instructions: {"seed", "mislead_share", "episodes": {kind: n}, "rows": {kind: n}}; None
    # without.
    instructions: dict | None = None

    @classmethod
    def from_dict(cls, d: dict) -> "CorpusInfo":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            warnings.warn(f"info.json: unknown keys {unknown} (written by a newer PromptDrive?)", stacklevel=2)
        return cls(**{k: v for k, v in d.items() if k in known})

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=True) + "\n"


def open_corpus(root: str | Path) -> CorpusInfo:
    """Read a corpus's info.json and check its format version."""
    path = storage.join(root, INFO_FILE)
    if storage.file_size(path) is None:
        raise NotACorpus(f"{path}: no corpus here (pd-describe writes {INFO_FILE})")
    try:
        data = json.loads(storage.read_bytes(path))
    except (OSError, ValueError) as e:
        raise NotACorpus(f"{path}: unreadable ({e})") from None
    if not isinstance(data, dict):
        raise NotACorpus(f"{path}: not a corpus's info (expected a JSON object)")
    info = CorpusInfo.from_dict(data)
    # Another major has other rows; a minor only adds fields (an older one lacks them, a newer one's are ignored).
    if _major(info.version) != _major(CORPUS_VERSION):
        hint = (f"rebuild it from its logs with `pd-describe {info.source_run or 'RUN'} --out {root}`"
                if _major(info.version) < _major(CORPUS_VERSION) else "upgrade promptdrive to read it")
        raise CorpusVersionError(f"{path}: corpus format {info.version}, this PromptDrive reads {CORPUS_VERSION}; "
                                 f"{hint}")
    return info


class CorpusIntegrityError(PromptDriveError):
    """A shard that is not the one info.json lists: missing, another size or another sha256."""


def verify_shards(root: str | Path, info: CorpusInfo, hashes: bool = True, splits: tuple[str, ...] = SPLITS) -> int:
    """Check that every shard of `splits` listed in info.json is there with its size and (if `hashes`) its sha256;
    returns the bytes checked. A damaged shard, or one copied over another, fails here rather than training on."""
    checked = 0
    for shard in info.shards:
        if shard["split"] not in splits:
            continue
        path = storage.join(root, shard["path"])
        size = storage.file_size(path)
        if size is None:
            raise CorpusIntegrityError(f"{path}: shard listed in info.json is missing")
        if size != shard["bytes"]:
            raise CorpusIntegrityError(f"{path}: {size} bytes, info.json lists {shard['bytes']} (damaged or replaced)")
        if hashes and storage.sha256(path) != shard["sha256"]:
            raise CorpusIntegrityError(f"{path}: sha256 differs from info.json's (damaged or replaced); rebuild the "
                                       "corpus with pd-describe")
        checked += size
    return checked


def _major(version: str) -> int:
    """The major number of a version string ("2.0" -> 2); -1 when it has none."""
    head = str(version).split(".")[0]
    return int(head) if head.isdigit() else -1


def is_corpus(folder: str | Path) -> bool:
    """Whether `folder` holds a corpus: its info.json says so (corpora written before the "format" key are
    recognised by their keys)."""
    try:
        info = json.loads((Path(folder) / INFO_FILE).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(info, dict):
        return False
    if "format" in info:
        return info["format"] == CORPUS_FORMAT
    return {"version", "split_rule", "shards"} <= set(info)


# Parquet options of the shards. Dictionary encoding and min/max statistics only where they help (ids, names,
# text; not camera, range image or BEV bytes, where hashing and comparing them cost a third of the writing).
_BULK_COLUMNS = ("camera", "lidar_range_cm", "lidar_bev")


def _leaf_columns(schema: pa.Schema) -> list[str]:
    """Parquet's dotted paths of the schema's leaf columns (what per-column writer options name)."""
    sink = pa.BufferOutputStream()
    pq.write_table(schema.empty_table(), sink)
    parquet = pq.ParquetFile(pa.BufferReader(sink.getvalue())).schema
    return [parquet.column(i).path for i in range(len(parquet))]


_SMALL_LEAVES = [c for c in _leaf_columns(SCHEMA) if c.split(".")[0] not in _BULK_COLUMNS]
# zstd on the camera too: the synthetic JPEGs (shared headers, flat regions) shrink 2.4x more (measured).
_WRITER_OPTIONS = {"compression": "zstd", "use_dictionary": _SMALL_LEAVES, "write_statistics": _SMALL_LEAVES}


class ShardWriter:
    """Streams rows of one split into shards of at most `max_bytes`, each written under a temporary name and
    renamed when closed, a row group per `row_group_rows` rows whatever the batches they come in; memory holds
    one row group and a batch at most."""

    def __init__(self, root: Path, split: str, max_bytes: int = MAX_SHARD_BYTES, row_group_rows: int = ROW_GROUP_ROWS):
        self.root, self.split, self.max_bytes, self.row_group_rows = Path(root), split, max_bytes, row_group_rows
        self.shards: list[dict] = []
        self._rows: list[dict] = []  # rows given one by one (add), not yet a table
        self._pending: list[pa.Table] = []  # tables not yet written, in order
        self._pending_rows = 0
        self._writer = None
        self._tmp = None
        self._shard_rows = 0
        self._schema = schema_with_features()

    def add(self, row: dict) -> None:
        """One row (a dict by column name, as pa.Table.from_pylist takes it)."""
        self._rows.append(row)
        if len(self._rows) >= self.row_group_rows:
            self._take_rows()
            self._write_full_groups()

    def add_batch(self, batch: pa.RecordBatch | pa.Table) -> None:
        """Rows of SCHEMA, in order after those given before."""
        self._take_rows()
        table = pa.Table.from_batches([batch]) if isinstance(batch, pa.RecordBatch) else batch
        self._pending.append(table)
        self._pending_rows += table.num_rows
        self._write_full_groups()

    def _take_rows(self) -> None:
        if self._rows:
            self._pending.append(pa.Table.from_pylist(self._rows, schema=self._schema))
            self._pending_rows += len(self._rows)
            self._rows = []

    def _write_full_groups(self) -> None:
        while self._pending_rows >= self.row_group_rows:
            self._write_group(self.row_group_rows)

    def _write_group(self, n: int) -> None:
        """Write the first n pending rows as one row group."""
        table = pa.concat_tables(self._pending) if len(self._pending) > 1 else self._pending[0]
        group, rest = table.slice(0, n), table.slice(n)
        self._pending, self._pending_rows = ([rest] if rest.num_rows else []), rest.num_rows
        if self._writer is None:
            rel = SHARD_PATH.format(split=self.split, index=len(self.shards))
            final = self.root / rel
            final.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = temporary_name(final)
            self._rel = rel
            self._writer = pq.ParquetWriter(self._tmp, self._schema, **_WRITER_OPTIONS)
            self._shard_rows = 0
        self._writer.write_table(group.replace_schema_metadata(self._schema.metadata), row_group_size=n)
        self._shard_rows += n
        if self._tmp.stat().st_size >= self.max_bytes:
            self._close_shard()

    def _flush(self) -> None:
        self._take_rows()
        self._write_full_groups()
        if self._pending_rows:
            self._write_group(self._pending_rows)

    def _close_shard(self) -> None:
        self._writer.close()
        final = self.root / self._rel
        os.replace(self._tmp, final)
        self.shards.append({"path": self._rel, "split": self.split, "rows": self._shard_rows,
                            "bytes": final.stat().st_size, "sha256": sha256_of(final)})
        self._writer = None

    def close(self) -> list[dict]:
        self._flush()
        if self._writer is not None:
            self._close_shard()
        return self.shards

    def abort(self) -> None:
        self._rows, self._pending, self._pending_rows = [], [], 0
        if self._writer is not None:
            self._writer.close()
            self._tmp.unlink(missing_ok=True)
            self._writer = None


# What every number means: the card states it, docs/corpus.md explains it.
CONVENTIONS = [
    "## Conventions", "",
    "- Units: metres, m/s, m/s², seconds, degrees in the text; radians in the `yaw` columns.",
    "- Ego frame: origin at the ego's centre, x forward, y left (waypoints, target point, object x/y). World "
    "frame: the town's (x, y, yaw), GPS-like latitude/longitude on a local tangent plane.",
    "- Waypoints: the ego's own future centre positions at 0.5, 1.0, 1.5, 2.0 s, in the ego frame of the frame; "
    "`waypoints_valid` counts those before the route's end (the rest hold its last pose; the text says so).",
    "- Controls: steer in [-1, 1], positive = left (CARLA's sign is the opposite); throttle and brake in [0, 1]. "
    "`steer`/`throttle`/`brake` are the expert's controls at this frame (the label); `prev_*` the control applied "
    "at the previous 20 Hz tick, the only control the prompt gives.",
    "- Lanes: `lane_index` 0 is the rightmost lane; the text counts from 1 (lane 1 = rightmost).",
    "- Distances: an object's distance is centre to centre, straight line (the only one the text gives for an "
    "object, in perception and reason alike); a traffic light's or stop sign's is the ego's front bumper to the "
    "stop line; the goal's is the front bumper to the route's end; `facts.lead_gap` is bumper to bumper along the "
    "route (a column only).",
    "- Bearings: 45° sectors of the object's direction from the ego (ahead, ahead on the left, beside me on the "
    "left, behind on the left, behind, ...). Motion: stopped below 0.3 m/s, else its heading relative to the ego's "
    "(going my way, oncoming / passing the other way / moving away, crossing from left to right, ...).",
    "- Reasons: led by what the controls do (braking, stopped, easing off, accelerating, keeping, following, "
    "approaching, moving on), then the cause (`facts.cause`: lane, turn, light, stop sign, follow, yield, goal).",
    "- Numbers in the text are the float32 columns at the codec's precision (2 decimals for waypoints and "
    "controls, 1 for speeds, distances and times).",
    "- Range image: `lidar_range_cm` is (beams, azimuths) uint16 little-endian centimetres, row 0 the lowest beam, "
    "0 = no return (sizes under Sensors).",
]


def sensors_text(info: CorpusInfo) -> list[str]:
    """The card's Sensors section: the geometry and the command vocabulary info.json records."""
    lines = ["## Sensors", ""]
    if info.sensors is None:
        return lines + [f"- corpus format {info.version} records no geometry (rebuild it with pd-describe)"]
    camera, lidar = info.sensors.get("camera"), info.sensors.get("lidar")
    if camera:
        views = ", ".join(f"{c['name']} (yaw {c['yaw_deg']:g}°, fx {c['fx']:.1f} px)" for c in camera["cameras"])
        lines.append(f"- camera: {camera['image_height']}×{camera['image_width']} {camera['format'].upper()}, "
                     f"views side by side: {views}")
    if lidar:
        lines.append(f"- LiDAR: {lidar['beams']} beams from {lidar['fov_down_deg']:g}° to {lidar['fov_up_deg']:g}° × "
                     f"{lidar['azimuths']} azimuths (column j at −180° + (j + ½)·{360 / lidar['azimuths']:g}°), "
                     f"{lidar['max_range']:g} m, mounted at ({lidar['x']:g}, {lidar['y']:g}, {lidar['z']:g}) m in the "
                     f"ego frame; `lidar_range_cm` is ({lidar['beams']}, {lidar['azimuths']})")
    if not camera and not lidar:
        lines.append("- no sensors in the logs")
    if info.bev_grid:
        g = info.bev_grid
        rows, cols = round(g["ahead_m"] * g["pixels_per_m"]), round(2 * g["side_m"] * g["pixels_per_m"])
        lines.append(f"- BEV grid: (2, {rows}, {cols}), {g['pixels_per_m']:g} px/m, {g['ahead_m']:g} m ahead, "
                     f"±{g['side_m']:g} m, split {g['split_height']:g} m above the ground, counts clipped at "
                     f"{g['clip']}" + ("" if info.bev else " (`lidar_bev` is null: the trainer makes it)"))
    if info.commands:
        lines.append("- commands (`command`): " + ", ".join(
            f"{name} ({i})" for i, name in sorted((int(k), v) for k, v in info.commands.items())))
    return lines + ["", "info.json's `sensors`, `bev_grid` and `commands` hold them in full."]


def tasks_text(info: CorpusInfo) -> list[str]:
    """The card's section on tasks 2 and 3: the mix, both readings of the paper's 20/80, the rule and the sources."""
    if not info.tasks:
        return []
    t, e = info.tasks, info.error_data or {}
    rows = ", ".join(f"task {k} ({TASKS[int(k)]}) {v}" for k, v in sorted(info.task_counts.items()))
    mined = e.get("mined", {})
    out = ["## Tasks 2 and 3", "",
           f"- rows: {rows}",
           f"- error data: {e.get('frames', 0)} frames of this corpus mined, {e.get('error_frames', 0)} of them the "
           f"base model's errors (across the mined folders: {mined.get('error', 0)} of {mined.get('mined', 0)}, "
           f"share {mined.get('error_share', 0)})",
           f"- error rule: {json.dumps(e.get('rule', {}), sort_keys=True)} (an error when |d_throttle| + |d_brake| > "
           "pedal, |d_steer| > steer or the 2 s waypoint's L2 > waypoint_m; with target_share, that share of the "
           "mined frames with the largest deviations)",
           f"- the paper's 20/80, read as the task of each error frame: task 2 with probability {t['task2']}, task 3 "
           f"with {t['task3']}, drawn from the seed {t['seed']} and the sample id, among the frames that can be "
           f"re-queried (next line); the others are task 3, so task 2's share of the "
           f"{e.get('error_rows', 0)} error rows is at most {t['task2']} (task counts above)",
           f"- a task-2 (re-query) row only where the proposal's controls and waypoints disagree by more than "
           f"{t.get('requery_above')} (Σ |own − PID|), the trigger the lm agent re-queries on; other error frames "
           "are task 3",
           f"- error_share {t['error_share']}: the share of error frames given an error row; keep_share "
           f"{t['keep_share']}: the share of non-error mined frames given a task-3 row that keeps the proposal "
           f"({e.get('keep_rows', 0)} rows); every task-1 row is kept",
           "- a frame's rows share its sample_id, split and error data; (sample_id, task) identifies a row",
           "- sources: " + "; ".join(f"{s['folder']} ({s['split']}, checkpoint {s['checkpoint']}, sha256 "
                                     f"{str(s['checkpoint_sha256'])[:12]})" for s in e.get("sources", [])), ""]
    return out


# Hugging Face's size_categories buckets (the Hub's card metadata), by the row count's upper bound.
_SIZE_CATEGORIES = ((10**3, "n<1K"), (10**4, "1K<n<10K"), (10**5, "10K<n<100K"), (10**6, "100K<n<1M"),
                    (10**7, "1M<n<10M"), (10**8, "10M<n<100M"), (10**9, "100M<n<1B"), (10**10, "1B<n<10B"),
                    (10**11, "10B<n<100B"), (10**12, "100B<n<1T"))


def size_category(rows: int) -> str:
    """The Hub's size_categories bucket of a row count."""
    return next((name for bound, name in _SIZE_CATEGORIES if rows < bound), "n>1T")


def features_yaml(features: dict | None = None) -> list:
    """features_of() in the card's YAML form (`- name: ..., dtype: ...`), as Hugging Face `datasets` writes it
    (Features._to_yaml_list: lists as `list:` with their `length`, structs as `struct:`, the Image as a dtype)."""
    def simplify(inner: dict):
        if list(inner) == ["dtype"]:
            return inner["dtype"]
        return inner["struct"] if list(inner) == ["struct"] else inner

    def feat(f: dict) -> dict:
        kind = f.get("_type")
        if kind == "List":
            return {"list": simplify(feat(f["feature"])), **({"length": f["length"]} if "length" in f else {})}
        if kind == "Value":
            return {"dtype": f["dtype"]}
        if kind == "Image":
            return {"dtype": "image"}
        return {"struct": [{"name": k, **feat(v)} for k, v in f.items()]}

    return feat(features_of() if features is None else features)["struct"]


# YAML 1.1 words a plain scalar would turn into a bool or null somewhere: quoted.
_YAML_WORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null", "~"}


def _yaml_scalar(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    text = str(value)
    plain = (text[:1].isalpha() or text[:1] == "_") and text.lower() not in _YAML_WORDS and all(
        c.isalnum() or c in "_-./*<>" for c in text)
    return text if plain else json.dumps(text)  # a JSON string is a YAML double-quoted scalar


def yaml_lines(obj, indent: int = 0) -> list[str]:
    """Block YAML of dicts, lists and scalars, laid out as the Hub's cards are (a list under its key, unindented):
    written here so the card needs no YAML library."""
    pad, out = " " * indent, []
    if isinstance(obj, dict):
        for key, value in obj.items():
            if isinstance(value, (dict, list)) and value:
                out.append(f"{pad}{key}:")
                out += yaml_lines(value, indent + 2 if isinstance(value, dict) else indent)
            else:
                out.append(f"{pad}{key}: " + (("{}" if isinstance(value, dict) else "[]")
                                              if isinstance(value, (dict, list)) else _yaml_scalar(value)))
        return out
    for item in obj:
        if isinstance(item, (dict, list)) and item:
            sub = yaml_lines(item, indent + 2)
            out += [f"{pad}- {sub[0][indent + 2:]}", *sub[1:]]
        else:
            out.append(f"{pad}- {_yaml_scalar(item)}")
    return out


def dtype_text(t: pa.DataType) -> str:
    """A column's Arrow type in a table cell: list<float32>[2], struct, ..."""
    if pa.types.is_struct(t):
        return "struct"
    if pa.types.is_fixed_size_list(t):
        return f"list<{dtype_text(t.value_type)}>[{t.list_size}]"
    if pa.types.is_list(t):
        return f"list<{dtype_text(t.value_type)}>"
    return {"float": "float32", "double": "float64"}.get(str(t), str(t))


def instructions_text(info: CorpusInfo) -> list[str]:
    """The card's line on the instruction episodes (pd-describe --instructions); none without them."""
    i = info.instructions
    if not i:
        return ["- instructions: none (build with --instructions for the instruction episodes)"]
    kinds = ("navigation", "notice", "misleading")
    return [f"- instructions (seed {i['seed']}, misleading share {i['mislead_share']}): "
            + ", ".join(f"{k} {i['episodes'].get(k, 0)} said, in force over {i['rows'].get(k, 0)} rows" for k in kinds)
            + "; a row's `instruction` column holds what was said, its kind and whether the target follows or "
              "declines it (docs/corpus.md)"]


def struct_fields(schema: pa.Schema = SCHEMA) -> list[tuple[str, pa.DataType]]:
    """(`column.field`, type) of every struct field, depth first (a list of structs: its items' fields); the camera
    is Hugging Face's Image, documented whole."""
    out = []

    def walk(prefix: str, t: pa.DataType) -> None:
        while pa.types.is_list(t) or pa.types.is_fixed_size_list(t):
            t = t.value_type
        if pa.types.is_struct(t):
            for i in range(t.num_fields):
                f = t.field(i)
                out.append((f"{prefix}.{f.name}", f.type))
                walk(f"{prefix}.{f.name}", f.type)

    for f in schema:
        if f.name != "camera":
            walk(f.name, f.type)
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|") or "—"


def columns_text() -> list[str]:
    """The card's Columns section, from SCHEMA and COLUMN_DOCS."""
    head = ["| column | dtype | shape | units | frame | meaning |", "|---|---|---|---|---|---|"]

    def rows(names_types) -> list[str]:
        return [f"| `{n}` | `{'Image' if n == 'camera' else dtype_text(t)}` | "
                + " | ".join(_cell(part) for part in COLUMN_DOCS[n]) + " |" for n, t in names_types]

    return ["## Columns", "",
            "Numbers are typed Parquet columns (Parquet keeps their byte order); the binary columns hold raw arrays, "
            "their layout and byte order given. Shapes are per row; — is a scalar, or no unit or frame.", "",
            *head, *rows((f.name, f.type) for f in SCHEMA), "", "Struct fields:", "",
            *head, *rows(struct_fields()), ""]


def card_text(info: CorpusInfo, name: str, statistics: list[str] | None = None) -> str:
    """The dataset card: the Hugging Face YAML header (configs, splits, features, licence, size), then what it holds.
    `statistics`: the Statistics section, counted from the shards (datasets/card.py); None: not counted."""
    splits = [s for s in SPLITS if info.counts.get(s)]
    header = {
        "license": "apache-2.0", "language": ["en"], "pretty_name": f"PromptDrive {name}",
        "size_categories": [size_category(sum(info.counts.values()))],
        "task_categories": ["text-generation", "robotics"],
        "tags": ["autonomous-driving", "multimodal", "sumo", "highway-env"],
        "configs": [{"config_name": "default",
                     "data_files": [{"split": s, "path": f"data/{s}-*.parquet"} for s in splits]}],
        "dataset_info": {"features": features_yaml(info.features or None), "splits": [
            {"name": s, "num_bytes": sum(sh["bytes"] for sh in info.shards if sh["split"] == s),
             "num_examples": info.counts[s]} for s in splits]},
    }
    if statistics is None:
        statistics = ["## Statistics", "", "- not counted (datasets/card.py `write_card` counts them from the shards)"]
    lines = ["---", *yaml_lines(header), "---", "", f"# {name}", "",
             "Driving frames compiled into prompts and targets by PromptDrive `pd-describe`, for training language",
             "models with multi-modal prefix tokens to drive (task 1: drive"
             + ("; 2: re-query; 3: correction" if info.tasks else "") + ").", "",
             f"- corpus format {info.version}; source run `{info.source_run}` (config {info.source_config_hash})",
             "- rows: " + ", ".join(f"{s} {info.counts[s]}" for s in splits),
             f"- split rule: {info.split_rule}",
             "- templates: " + ", ".join(f"{k} {v['id']}@{v['version']} ({v['sha256'][:12]})"
                                         for k, v in sorted(info.templates.items())),
             f"- sampling: cruise_keep {info.cruise_keep} (seed {info.cruise_seed}): {info.cruise_dropped} repetitive "
             "cruising frames left out" if info.cruise_keep < 1 else "- sampling: every frame kept (cruise_keep 1.0)",
             f"- recovery data: {info.perturbed_frames} frames inside perturbation episodes (pd-collect --perturb), "
             f"{'kept, marked in the perturbed column' if info.perturbed == 'keep' else 'dropped'}",
             f"- lidar_bev: {'filled (--bev)' if info.bev else 'null (build with --bev to fill it)'}",
             *instructions_text(info), "",
             *statistics, "", *CONVENTIONS, "", *sensors_text(info), "", *tasks_text(info),
             "## Load it", "", "```python",
             "import pyarrow.dataset as ds; t = ds.dataset('data', format='parquet').to_table()",
             "import duckdb; duckdb.sql(\"SELECT prompt, target FROM 'data/*.parquet' LIMIT 3\")",
             "import polars as pl; pl.scan_parquet('data/*.parquet').select('prompt', 'target').head(3).collect()",
             "from datasets import load_dataset",
             "load_dataset('parquet', data_files={'train': 'data/train-*.parquet'})",
             "```", "", *columns_text()]
    return "\n".join(lines)
