"""The object-level planner: the learning ceiling of docs/evaluation.md ("Where the loop breaks"). PlanT-style
(Renz et al., CoRL 2022): one token per object, per route point ahead, for the light and the stop sign the car
approaches and for the car itself, a few transformer layers, the car's token read out as the 4 waypoints that the
waypoint controller drives. It is trained on a corpus's frames, read back from their logs as the logs record them
(/perception/objects, /route/plan, /perception/affordances, /labels/waypoints), and driven in closed loop with the
same records made live (pd-eval run --agent planner: privileged perception, marked as such).

It reads no camera or LiDAR: where it drives and the sensor driver does not, the corpus teaches driving and the
driver's perception is what fails; where it fails too, the data does.

    pd-train planner --data corpora/c400 --out ckpt/planner --steps 4000
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from torch import nn

from promptdrive.collector.agent import Perception
from promptdrive.collector.reader import RouteLog
from promptdrive.common.definitions import COMMANDS, N_WAYPOINTS
from promptdrive.common.errors import PromptDriveError
from promptdrive.common.hashing import json_digest
from promptdrive.common.outputs import OutputKind, atomic_path, claim_output, read_json_object, write_json_atomic
from .data import verified_corpus

PLANNER_FILE, WEIGHTS_FILE = "planner.json", "planner.pt"
PLANNER_RUN = OutputKind("planner training run", f"one holds the {PLANNER_FILE} of pd-train planner",
                         lambda folder: (folder / PLANNER_FILE).is_file())
FORMAT = 1  # bumped when the tokens change: a checkpoint of another format is refused

# Tokens: the car, then objects nearest first, route points, the light, the stop sign (docs/evaluation.md).
EGO, OBJECT, ROUTE, LIGHT, SIGN = range(5)
MAX_OBJECTS = 24  # the nearest ones within OBJECT_RANGE
OBJECT_RANGE = 40.0  # [m]
ROUTE_EVERY = 3  # every third of the route's next points (1 m apart): points 3, 6, ... 30 m ahead
MAX_ROUTE = 10
FEATURES = 14
TOKENS = 1 + MAX_OBJECTS + MAX_ROUTE + 2
CLASS_GROUPS = {"car": 0, "truck": 0, "bus": 0, "motorcycle": 0, "bicycle": 1, "pedestrian": 2, "static": 3}
LIGHTS = ("red", "yellow", "green")
POSITION_SCALE, SPEED_SCALE, SIZE_SCALE, FAR_SCALE = 20.0, 10.0, 5.0, 50.0


class PlannerProblem(PromptDriveError):
    """A planner checkpoint or corpus that cannot be used."""


@dataclass
class PlannerConfig:
    width: int = 64
    heads: int = 4
    layers: int = 3
    steps: int = 4000
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0


def tokens_of(speed: float, perception: Perception) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features [TOKENS, FEATURES] float32, token types [TOKENS] int64, mask [TOKENS] bool: True where a token
    is real) of one frame, everything in the ego frame (x forward, y left) as the log records it."""
    feats = np.zeros((TOKENS, FEATURES), np.float32)
    types = np.zeros(TOKENS, np.int64)
    real = np.zeros(TOKENS, bool)
    plan, aff = perception.plan, perception.affordances
    command = np.zeros(len(COMMANDS), np.float32)
    command[list(COMMANDS).index(plan.command_name)] = 1.0
    feats[0, :3] = speed / SPEED_SCALE, plan.far_target[0] / FAR_SCALE, plan.far_target[1] / FAR_SCALE
    feats[0, 3:3 + len(COMMANDS)] = command
    types[0], real[0] = EGO, True
    k = 1
    near = sorted((o for o in perception.objects if o.distance <= OBJECT_RANGE), key=lambda o: o.distance)
    for o in near[:MAX_OBJECTS]:
        group = np.zeros(4, np.float32)
        group[CLASS_GROUPS.get(o.cls, 0)] = 1.0
        feats[k, :12] = (o.x / POSITION_SCALE, o.y / POSITION_SCALE, math.cos(o.yaw), math.sin(o.yaw),
                         o.vx / SPEED_SCALE, o.vy / SPEED_SCALE, o.length / SIZE_SCALE, o.width / SIZE_SCALE, *group)
        feats[k, 12:14] = o.lane_relation == "same_lane", o.lane_relation == "crossing"
        types[k], real[k] = OBJECT, True
        k += 1
    k = 1 + MAX_OBJECTS
    for j, (x, y) in enumerate(plan.next_points[ROUTE_EVERY - 1::ROUTE_EVERY][:MAX_ROUTE]):
        feats[k + j, :3] = x / POSITION_SCALE, y / POSITION_SCALE, (j + 1) / MAX_ROUTE
        types[k + j], real[k + j] = ROUTE, True
    k = 1 + MAX_OBJECTS + MAX_ROUTE
    light = aff.traffic_light
    if light is not None:
        feats[k, LIGHTS.index(light["state"])] = 1.0
        feats[k, 3] = light["distance"] / FAR_SCALE
        types[k], real[k] = LIGHT, True
    if aff.stop_sign is not None:
        feats[k + 1, 0] = aff.stop_sign["distance"] / FAR_SCALE
        types[k + 1], real[k + 1] = SIGN, True
    return feats, types, real


class ObjectPlanner(nn.Module):
    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.embed = nn.Linear(FEATURES, cfg.width)
        self.kind = nn.Embedding(5, cfg.width)
        layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, 2 * cfg.width, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.head = nn.Sequential(nn.Linear(cfg.width, cfg.width), nn.ReLU(), nn.Linear(cfg.width, 2 * N_WAYPOINTS))

    def forward(self, feats: torch.Tensor, types: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
        """[B, N_WAYPOINTS, 2] waypoints [m], ego frame."""
        h = self.encoder(self.embed(feats) + self.kind(types), src_key_padding_mask=~real)
        return self.head(h[:, 0]).view(-1, N_WAYPOINTS, 2) * POSITION_SCALE


def corpus_frames(root: Path, info, split: str) -> tuple[list[tuple[float, Perception]], np.ndarray, np.ndarray]:
    """The task-1 rows of `split` of the corpus at `root` (its `info`), read back from their logs:
    ([(speed, perception)], waypoints [N, 4, 2], how many of each row's waypoints are real [N])."""
    wanted: dict[str, set[int]] = {}
    for shard in (s for s in info.shards if s["split"] == split):
        table = pq.read_table(root / shard["path"], columns=["log", "frame", "task"]).to_pydict()
        for log, frame, task in zip(table["log"], table["frame"], table["task"]):
            if task == 1:
                wanted.setdefault(log, set()).add(frame)
    source = Path(info.source_run)
    inputs, labels, valid = [], [], []
    for log in sorted(wanted):
        path = source / log
        if not path.is_file():
            raise PlannerProblem(f"{path}: the log of {len(wanted[log])} {split} rows of {root} is missing; the "
                                 "planner reads its frames from the corpus's logs (info.json's source_run)")
        for f in RouteLog(path).frames(sensors=False):
            if f.index in wanted[log]:
                inputs.append((f.ego.speed, Perception(f.objects, f.plan, f.affordances)))
                labels.append(f.waypoints)
                valid.append(f.waypoints_valid)
    return inputs, np.asarray(labels, np.float32).reshape(-1, N_WAYPOINTS, 2), np.asarray(valid, np.int64)


def _tensors(inputs: list[tuple[float, Perception]], labels: np.ndarray, valid: np.ndarray) -> dict | None:
    if not inputs:
        return None
    parts = [tokens_of(speed, p) for speed, p in inputs]
    mask = np.arange(N_WAYPOINTS)[None, :] < valid[:, None]
    return {"feats": torch.from_numpy(np.stack([p[0] for p in parts])),
            "types": torch.from_numpy(np.stack([p[1] for p in parts])),
            "real": torch.from_numpy(np.stack([p[2] for p in parts])),
            "waypoints": torch.from_numpy(labels), "valid": torch.from_numpy(mask)}


def _l1(pred: torch.Tensor, batch: dict) -> torch.Tensor:
    """Mean L1 [m] per real waypoint coordinate."""
    weight = batch["valid"].unsqueeze(-1).float().expand_as(pred)
    return ((pred - batch["waypoints"]).abs() * weight).sum() / weight.sum().clamp(min=1.0)


def train_planner(data: Path, out: Path, cfg: PlannerConfig, quiet: bool = False) -> dict:
    """Train on `data`'s train split, measure on its validation split, write out/planner.pt and planner.json.
    Returns the record written to planner.json."""
    out = claim_output(out, PLANNER_RUN, {"corpus (--data)": data})
    info = verified_corpus(data, ("train", "validation"))
    torch.manual_seed(cfg.seed)
    started = time.perf_counter()
    train = _tensors(*corpus_frames(data, info, "train"))
    val = _tensors(*corpus_frames(data, info, "validation"))
    if train is None:
        raise PlannerProblem(f"--data {data}: no task-1 train rows to learn from")
    n, n_val = len(train["feats"]), 0 if val is None else len(val["feats"])
    if not quiet:
        print(f"pd-train planner: {n} train and {n_val} validation frames read from the logs "
              f"({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    model = ObjectPlanner(cfg)
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    warmup = max(1, cfg.steps // 20)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda k: min(1.0, (k + 1) / warmup) * 0.5 * (
        1.0 + math.cos(math.pi * min(k, cfg.steps) / cfg.steps)))  # a linear warm-up, then cosine to 0
    draw = torch.Generator().manual_seed(cfg.seed)
    for step in range(1, cfg.steps + 1):
        rows = torch.randint(0, n, (cfg.batch_size,), generator=draw)
        batch = {k: v[rows] for k, v in train.items()}
        loss = _l1(model(batch["feats"], batch["types"], batch["real"]), batch)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        if not quiet and (step % 250 == 0 or step == cfg.steps):
            spent = time.perf_counter() - started
            print(f"pd-train planner: step {step}/{cfg.steps} loss {loss.item():.3f} m ({spent:.0f} s)",
                  file=sys.stderr)
    model.eval()
    val_l1 = baseline = None
    if val is not None:
        with torch.no_grad():
            val_l1 = round(float(_l1(model(val["feats"], val["types"], val["real"]), val)), 4)
            baseline = round(float(_l1(torch.zeros_like(val["waypoints"]), val)), 4)  # the car that stands still
    record = {"format": FORMAT, "config": asdict(cfg), "corpus": str(data), "corpus_hash": json_digest(info.shards),
              "train_frames": n, "validation_frames": n_val, "val_waypoint_l1": val_l1, "val_standing_l1": baseline,
              "minutes": round((time.perf_counter() - started) / 60, 2)}
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / WEIGHTS_FILE) as tmp:
        torch.save(model.state_dict(), tmp)
    write_json_atomic(out / PLANNER_FILE, record)
    return record


def load_planner(ckpt: str | Path) -> tuple[ObjectPlanner, dict]:
    """The trained planner of a pd-train planner --out folder, or PlannerProblem naming what is wrong."""
    folder = Path(ckpt)
    record = read_json_object(folder / PLANNER_FILE)
    if record is None or not (folder / WEIGHTS_FILE).is_file():
        raise PlannerProblem(f"--ckpt {ckpt}: not a trained planner (expected {PLANNER_FILE} and {WEIGHTS_FILE} "
                             "from pd-train planner)")
    if record.get("format") != FORMAT:
        raise PlannerProblem(f"--ckpt {ckpt}: planner format {record.get('format')}, expected {FORMAT}; retrain it")
    model = ObjectPlanner(PlannerConfig(**record["config"]))
    model.load_state_dict(torch.load(folder / WEIGHTS_FILE, weights_only=True))
    return model.eval(), record


def plan_waypoints(model: ObjectPlanner, speed: float, perception: Perception) -> list[tuple[float, float]]:
    feats, types, real = (torch.from_numpy(a)[None] for a in tokens_of(speed, perception))
    with torch.no_grad():
        out = model(feats, types, real)[0].numpy()
    return [(float(x), float(y)) for x, y in out]


def summary(record: dict) -> str:
    val = ("no validation rows" if record["val_waypoint_l1"] is None else
           f"validation waypoint L1 {record['val_waypoint_l1']:.3f} m (standing still: "
           f"{record['val_standing_l1']:.3f})")
    return f"planner: {record['train_frames']} train frames, {val}, {record['minutes']:.1f} min"
