"""Streams corpus shards into torch without loading a corpus into memory.

The rows of a split are cut into units of at most UNIT_ROWS rows (a slice of one row group). Every epoch the
units are shuffled with the seed and dealt to the (rank, worker) streams; each stream shuffles the rows of a unit,
decodes them (JPEG camera, LiDAR range image -> points -> pillars or BEV, with the geometry the corpus's info.json
records: CorpusGeometry), applies the angular viewpoint augmentation and yields whole batches. Batch k of a rank
comes from DataLoader worker k % workers, so a run resumed at step s skips exactly the batches it had consumed,
without decoding them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from promptdrive.common import storage
from promptdrive.common.definitions import CAUSES, N_WAYPOINTS, STOPPED_SPEED, WAYPOINT_DT
from promptdrive.common.errors import PromptDriveError
from promptdrive.collector.sensors.codecs import (
    BevGrid, CalibrationError, CameraLayout, LidarSpec, bev, decode_jpeg, decode_ranges, points_from_ranges,
    range_image,
)
from promptdrive.datasets.format import (
    CORPUS_VERSION, MINOR_COLUMNS, SCHEMA, CorpusInfo, open_corpus, verify_shards,
)

from .baselines import prediction

UNIT_ROWS = 64
# What the encoder takes (the paper's sizes; a corpus's geometry must fit them): the camera image, the square BEV
# grid the LiDAR is pillared on, and the driver's command embeddings.
ENCODER_IMAGE = (160, 704)
BEV_SIZE = 256
COMMAND_SLOTS = 7
PILLAR_FEATURES = 9  # x, y, z, offsets from the pillar's mean (3) and from its centre (2), range

DRIVER_COLUMNS = ["sample_id", "camera", "lidar_range_cm", "speed", "command", "far_target", "route_ahead",
                  "waypoints", "waypoints_valid", "steer", "throttle", "brake", "prev_steer", "prev_throttle",
                  "prev_brake", "error", "task", "perturbed", "stood_s"]
LM_COLUMNS = DRIVER_COLUMNS + ["system", "prompt", "target", "facts"]
# The driver's auxiliary perception labels (encoder.affordance_head), read from a row's facts: the cause of the
# expert's speed (facts.cause, one of the expert's CAUSES) and whether a red or yellow light, a stop sign or a
# vehicle in the lane is close ahead.
AFFORDANCE_CAUSES = CAUSES
AFFORDANCE_FLAGS = ("light_ahead", "stop_sign_ahead", "lead_ahead")
LIGHT_AHEAD_M, STOP_SIGN_AHEAD_M, LEAD_AHEAD_M = 30.0, 20.0, 15.0  # [m] "close ahead" of each flag
# Where the first two flags are set, the distance [m] from the front bumper to the light's or the sign's stop line
# (a share of the flag's reach): where a driver stops for what it sees (driver+guard).
AFFORDANCE_DISTANCES = ("light_distance", "stop_sign_distance")
AFFORDANCE_REACH_M = (LIGHT_AHEAD_M, STOP_SIGN_AHEAD_M)
# The rows the driver trains on: task 1 (drive). A frame's re-query and correction rows (tasks 2, 3) repeat its
# sensors and labels with another text, which only the LM reads.
DRIVER_TASKS = (1,)


class CorpusProblem(PromptDriveError):
    """A corpus that cannot feed training: names the folder or file and what was expected."""


@dataclass(frozen=True)
class CorpusGeometry:
    """What decoding a row needs, as the data records it: the camera's layout, the LiDAR's spec (None without that
    sensor), the BEV grid, and the command vocabulary as names in embedding order (by command id)."""

    camera: CameraLayout | None
    lidar: LidarSpec | None
    bev: BevGrid
    commands: tuple[str, ...]

    @classmethod
    def of(cls, calibration: dict, commands: dict, bev_grid: dict | None = None) -> CorpusGeometry:
        """From a recorded calibration (info.json's `sensors`, a log's or a live rig's), a command vocabulary
        (id -> name, ids as numbers or strings) and a BEV grid (TransFuser's when None); CalibrationError where the
        codecs cannot decode with them."""
        camera = CameraLayout.from_calibration(calibration["camera"]) if calibration.get("camera") else None
        lidar = LidarSpec.from_calibration(calibration["lidar"]) if calibration.get("lidar") else None
        grid = BevGrid.from_dict(bev_grid) if bev_grid else BevGrid()
        return cls(camera, lidar, grid, tuple(name for _, name in sorted((int(i), n) for i, n in commands.items())))

    @functools.cached_property
    def command_index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.commands)}

    def misfit(self) -> str:
        """What keeps the encoder from reading rows of this geometry ("" when nothing does)."""
        if self.camera is not None and (self.camera.height, self.camera.width) != ENCODER_IMAGE:
            return (f"its camera is {self.camera.height}×{self.camera.width}, the encoder takes "
                    f"{ENCODER_IMAGE[0]}×{ENCODER_IMAGE[1]}")
        if self.bev.shape != (BEV_SIZE, BEV_SIZE):
            return f"its BEV grid is {self.bev.shape[0]}×{self.bev.shape[1]}, the encoder takes {BEV_SIZE}×{BEV_SIZE}"
        if len(self.commands) > COMMAND_SLOTS:
            return f"it has {len(self.commands)} commands, the driver embeds {COMMAND_SLOTS}"
        return ""


def corpus_geometry(root: Path, info: CorpusInfo) -> CorpusGeometry:
    """The geometry a corpus's info.json records, checked against what the encoder takes; a CorpusProblem naming
    the folder for a corpus that records none (an edited info.json) or one the encoder cannot read."""
    missing = [k for k in ("sensors", "commands") if getattr(info, k) is None]
    if missing:
        raise CorpusProblem(f"{root}: corpus format {info.version} records no {' or '.join(missing)} in info.json "
                            f"(format {CORPUS_VERSION} does); rebuild it from its logs with "
                            f"`pd-describe {info.source_run or 'RUN'} --out {root}` (the rows come out the same)")
    try:
        geometry = CorpusGeometry.of(info.sensors, info.commands, info.bev_grid)
    except CalibrationError as e:
        raise CorpusProblem(f"{root}/info.json: {e}") from None
    misfit = geometry.misfit()
    if misfit:
        raise CorpusProblem(f"{root}: cannot train on this corpus: {misfit}")
    return geometry


@dataclass(frozen=True)
class Unit:
    index: int  # position in the split (seeds its shuffle and angles)
    shard: str
    row_group: int
    start: int  # rows [start, stop) of the row group
    stop: int
    picks: tuple | None = None  # the rows of the row group it holds when the split is filtered by task

    @property
    def size(self) -> int:
        return self.stop - self.start if self.picks is None else len(self.picks)

    def read(self, group):
        """Its rows of the row group's table."""
        return group.slice(self.start, self.size) if self.picks is None else group.take(list(self.picks))


def task_rows(file: pq.ParquetFile, row_group: int, tasks: tuple[int, ...]) -> np.ndarray | None:
    """The rows of a row group whose task is one of `tasks`; None when all are. The column's statistics decide
    most row groups (one task only) without reading it; a mixed one reads its int8 task column."""
    column = file.schema_arrow.get_field_index("task")
    stats = file.metadata.row_group(row_group).column(column).statistics
    if stats is not None and stats.has_min_max and stats.null_count == 0:
        if stats.min == stats.max:
            return None if stats.min in tasks else np.zeros(0, dtype=np.int64)
        if not any(stats.min <= t <= stats.max for t in tasks):
            return np.zeros(0, dtype=np.int64)
    task = file.read_row_group(row_group, columns=["task"]).column(0).to_numpy(zero_copy_only=False)
    keep = np.isin(task, tasks)
    return None if keep.all() else np.flatnonzero(keep)


def require_corpus(root: Path):
    """The corpus's info (its version checked), or a CorpusProblem naming the folder."""
    if not storage.is_remote(root) and not Path(root).is_dir():
        raise CorpusProblem(f"--data {root}: no such folder (build a corpus with pd-describe RUN --out {root})")
    info = open_corpus(root)
    horizon = {"count": N_WAYPOINTS, "dt": WAYPOINT_DT}
    if info.waypoints is not None and info.waypoints != horizon:
        raise CorpusProblem(f"--data {root}: its waypoints are {info.waypoints['count']} at "
                            f"{info.waypoints['dt']} s (info.json); the models and the waypoint controller are built "
                            f"for {N_WAYPOINTS} at {WAYPOINT_DT} s")
    return info


def verified_corpus(root: Path, splits: tuple[str, ...]):
    """The corpus's info once every shard of `splits` matches info.json (size and sha256): what every command that
    reads a corpus's rows checks first (pd-train, pd-mine, pd-eval offline, pd-train planner)."""
    info = require_corpus(root)
    verify_shards(root, info, splits=splits)
    return info


def split_units(root: str | Path, split: str, tasks: tuple[int, ...] | None = None) -> list[Unit]:
    """The units of `split`, in shard and row order (checks the corpus's version on the way); only the rows of
    `tasks` when given (task_rows)."""
    info = require_corpus(root)
    shards = [s for s in info.shards if s["split"] == split]
    if not shards:
        have = ", ".join(f"{k} {v}" for k, v in info.counts.items() if v) or "no rows"
        raise CorpusProblem(f"{root}: no {split!r} rows in this corpus ({have})")
    units = []
    for s in shards:
        path = storage.join(root, s["path"])
        if storage.file_size(path) is None:
            raise CorpusProblem(f"{path}: shard listed in info.json is missing")
        try:
            file = pq.ParquetFile(storage.open_input(path))
        except (OSError, ValueError) as e:  # pyarrow's ArrowInvalid is a ValueError; reached with --no-verify-shards
            raise CorpusProblem(f"{path}: not a readable Parquet shard ({e})") from None
        meta = file.metadata
        missing = sorted(set(SCHEMA.names) - set(MINOR_COLUMNS) - set(file.schema_arrow.names))
        if missing:
            raise CorpusProblem(f"{path}: columns {missing} missing; expected the corpus schema")
        for g in range(meta.num_row_groups):
            n = meta.row_group(g).num_rows
            picks = task_rows(file, g, tasks) if tasks is not None else None
            if picks is None:
                units += [Unit(len(units) + k, str(path), g, a, min(a + UNIT_ROWS, n))
                          for k, a in enumerate(range(0, n, UNIT_ROWS))]
            else:
                chunks = [tuple(int(r) for r in picks[a:a + UNIT_ROWS]) for a in range(0, len(picks), UNIT_ROWS)]
                units += [Unit(len(units) + k, str(path), g, c[0], c[-1] + 1, c) for k, c in enumerate(chunks)]
    if not units and tasks is not None:
        raise CorpusProblem(f"{root}: no {split!r} rows of task {', '.join(map(str, tasks or ()))} in this corpus")
    return units


def rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]], dtype=np.float32)


def camera_shift_px(degrees: float, focal_px: float) -> int:
    """The camera of a yawed ego, approximated as a horizontal shift of f·tan θ (f the centre view's focal length):
    exact at the centre of each view, a few pixels off at its edges and seams."""
    return round(focal_px * math.tan(math.radians(degrees)))


def shift_camera(image: np.ndarray, degrees: float, focal_px: float) -> np.ndarray:
    """The camera of an ego yawed `degrees` to the left: the content moves right (zeros fill the edge)."""
    px = camera_shift_px(degrees, focal_px)
    if px == 0:
        return image
    out = np.zeros_like(image)
    if px > 0:
        out[..., px:] = image[..., :-px]
    else:
        out[..., :px] = image[..., -px:]
    return out


def pillarize(points: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """PointPillars point features on the BEV grid: (M, 9) float32 features of the points inside it, and (M,)
    int64 flat pillar indices (row * columns + col; row 0 is the far end, col 0 the left edge, as `bev`)."""
    ahead, side, per_m = grid.ahead_m, grid.side_m, grid.pixels_per_m
    n_rows, n_cols = grid.shape
    rows = np.floor((ahead - points[:, 0]) * per_m)
    cols = np.floor((side - points[:, 1]) * per_m)
    inside = (rows >= 0) & (rows < n_rows) & (cols >= 0) & (cols < n_cols)
    p, rows, cols = points[inside], rows[inside].astype(np.int64), cols[inside].astype(np.int64)
    idx = rows * n_cols + cols
    counts = np.bincount(idx, minlength=n_rows * n_cols).astype(np.float32)
    feats = np.empty((len(p), PILLAR_FEATURES), dtype=np.float32)
    feats[:, :3] = p
    for k in range(3):
        mean = np.bincount(idx, weights=p[:, k], minlength=n_rows * n_cols) / np.maximum(counts, 1)
        feats[:, 3 + k] = p[:, k] - mean[idx]
    feats[:, 6] = p[:, 0] - (ahead - (rows + 0.5) / per_m)
    feats[:, 7] = p[:, 1] - (side - (cols + 0.5) / per_m)
    feats[:, 8] = np.hypot(p[:, 0], p[:, 1])
    return feats, idx


def is_keyframe(speed: float, throttle: float, brake: float, prev_brake: float, perturbed: bool = False) -> bool:
    """Where the expert's action changes, which a model reading its last control cannot learn from that control
    alone (the copycat problem): it drives off from a stop, or it starts or stops braking. Not a perturbed frame of
    recovery data: its last control was the perturbation's, not the expert's. (In DAgger rows the last control is
    the driver's: a keyframe there is where the expert would brake otherwise than the driver did.)"""
    if perturbed:
        return False
    return (speed < STOPPED_SPEED and throttle > 0.0) or ((brake > 0.0) != (prev_brake > 0.0))


REACTING_CAUSES = ("red_light", "yellow_light", "stop_sign", "yield", "follow")  # train.reacting_weight's rows


def driver_columns(encoder, train=None) -> list[str]:
    """The corpus columns a driver of this EncoderConfig (and TrainConfig) trains on: the facts too where its
    labels or weights read them."""
    reads_facts = encoder.affordance_head or (train is not None and train.reacting_weight != 1.0)
    return (DRIVER_COLUMNS + (["facts"] if reads_facts else [])
            + (["target_speed"] if encoder.target_speed_head else []))


def affordance_labels(facts: dict | None) -> tuple[np.int64, np.ndarray, np.ndarray]:
    """(cause index, the AFFORDANCE_FLAGS as 0/1, the AFFORDANCE_DISTANCES as shares of their reach, -1 where
    their flag is not set) of a row's facts; (-1, all -1, all -1) for a row without facts."""
    unset = np.full(len(AFFORDANCE_DISTANCES), -1.0, dtype=np.float32)
    if facts is None:
        return np.int64(-1), np.full(len(AFFORDANCE_FLAGS), -1.0, dtype=np.float32), unset

    def within(value, metres: float) -> bool:
        return value is not None and value < metres

    cause = facts.get("cause")
    flags = [facts.get("traffic_light") in ("red", "yellow") and within(facts.get("traffic_light_distance"),
                                                                        LIGHT_AHEAD_M),
             within(facts.get("stop_sign_distance"), STOP_SIGN_AHEAD_M),
             within(facts.get("lead_gap"), LEAD_AHEAD_M)]
    index = AFFORDANCE_CAUSES.index(cause) if cause in AFFORDANCE_CAUSES else -1
    distances = unset.copy()
    for k, (key, reach) in enumerate(zip(("traffic_light_distance", "stop_sign_distance"), AFFORDANCE_REACH_M)):
        if flags[k]:
            distances[k] = max(float(facts[key]), 0.0) / reach
    return np.int64(index), np.array(flags, dtype=np.float32), distances


def target_prior(far_target: np.ndarray, speed: float) -> np.ndarray:
    """(4, 2) float32: the current speed held towards the target point (straight ahead when it is within 1 m)."""
    distance = float(np.hypot(*far_target))
    direction = far_target / distance if distance > 1.0 else np.array([1.0, 0.0], dtype=np.float32)
    steps = speed * WAYPOINT_DT * np.arange(1, N_WAYPOINTS + 1, dtype=np.float32)
    return (steps[:, None] * direction[None, :]).astype(np.float32)


def decode_row(row: dict, lidar_input: str, geometry: CorpusGeometry, degrees: float) -> dict:
    """One corpus row as arrays, decoded with `geometry` (the corpus's), seen from an ego yawed `degrees` to the
    left (0: as logged)."""
    out = {"sample_id": row["sample_id"]}
    cam, camera = row["camera"], geometry.camera
    if cam is None or cam["bytes"] is None:
        raise CorpusProblem(f"row {row['sample_id']}: no camera image (collect with --sensors all)")
    if camera is None:
        raise CorpusProblem(f"row {row['sample_id']}: a camera image, but no camera calibration to decode it by")
    img = decode_jpeg(cam["bytes"], camera)
    if img is None:
        raise CorpusProblem(f"row {row['sample_id']}: camera is not a {camera.height}×{camera.width} JPEG")
    # RGB, CHW
    out["image"] = shift_camera(np.ascontiguousarray(img[..., ::-1].transpose(2, 0, 1)), degrees, camera.focal_px)
    spec = geometry.lidar
    if row["lidar_range_cm"] is None:
        raise CorpusProblem(f"row {row['sample_id']}: no LiDAR range image (collect with --sensors all)")
    if spec is None:
        raise CorpusProblem(f"row {row['sample_id']}: a range image, but no LiDAR calibration to decode it by")
    try:
        ranges = range_image(row["lidar_range_cm"], spec)
    except CalibrationError as e:
        raise CorpusProblem(f"row {row['sample_id']}: {e}") from None
    points = points_from_ranges(spec, decode_ranges(ranges))
    rot = rotation(-math.radians(degrees))
    if degrees:
        points = points.copy()
        points[:, :2] = points[:, :2] @ rot.T
    grid = geometry.bev
    if lidar_input == "pillars":
        out["pillar_features"], out["pillar_index"] = pillarize(points, grid)
    else:
        out["bev"] = bev(points, grid.pixels_per_m, grid.ahead_m, grid.side_m, grid.split_height, grid.clip)
    wps = np.asarray(row["waypoints"], dtype=np.float32).reshape(4, 2)
    out["waypoints"] = wps @ rot.T
    out["far_target"] = np.asarray(row["far_target"], dtype=np.float32) @ rot.T
    out["waypoints_valid"] = np.float32(row["waypoints_valid"])
    out["speed"] = np.float32(row["speed"])
    # The prior the driver predicts residuals over: the speed held towards the target point (what a car knows),
    # and the trivial baseline along the route's next points (for the validation figures).
    out["prior"] = target_prior(out["far_target"], float(row["speed"]))
    if row.get("route_ahead") is not None:
        ahead = np.asarray(row["route_ahead"], dtype=np.float32).reshape(-1, 2) @ rot.T
        out["route_prior"] = prediction("cv_route", float(row["speed"]), ahead).astype(np.float32)
    out["command"] = np.int64(geometry.command_index.get(row["command"], 0))
    out["controls"] = np.array([row["steer"], row["throttle"], row["brake"]], dtype=np.float32)
    # The control applied at the previous tick: what the car knows before it acts (the steer turns with the ego).
    out["last_control"] = np.array([row.get("prev_steer", 0.0), row.get("prev_throttle", 0.0),
                                    row.get("prev_brake", 0.0)], dtype=np.float32)
    out["keyframe"] = np.float32(is_keyframe(float(row["speed"]), row["throttle"], row["brake"],
                                             row.get("prev_brake", 0.0), bool(row.get("perturbed"))))
    # The uncertainty label (the base model's error data), -1 where the frame was not mined.
    out["uncertainty"] = np.float32(-1 if row.get("error") is None else row["error"])
    out["stood"] = np.float32(row.get("stood_s") or 0.0)  # what the car knows of its past (none before 4.2)
    if "target_speed" in row:  # the target-speed head's label
        out["target_speed"] = np.float32(row["target_speed"])
    if "facts" in row:
        out["cause"], out["affordances"], out["affordance_distances"] = affordance_labels(row["facts"])
        out["reacting"] = np.float32(out["cause"] >= 0 and AFFORDANCE_CAUSES[out["cause"]] in REACTING_CAUSES)
    for key in ("system", "prompt", "target", "facts"):
        if key in row:
            out[key] = row[key]
    out["augment_deg"] = np.float32(degrees)
    return out


def collate(samples: list[dict]) -> dict:
    """Stacks arrays; pillar points of the batch are concatenated, their indices offset per sample."""
    batch: dict = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if key == "pillar_index":
            batch[key] = torch.from_numpy(np.concatenate([v + i * BEV_SIZE * BEV_SIZE for i, v in enumerate(values)]))
        elif key == "pillar_features":
            batch[key] = torch.from_numpy(np.concatenate(values))
        elif isinstance(values[0], np.ndarray | np.generic):
            batch[key] = torch.from_numpy(np.stack(values))
        else:
            batch[key] = values
    return batch


class CorpusStream(torch.utils.data.IterableDataset):
    """Batches of one split, streamed (see the module's doc). `infinite` streams epoch after epoch (training);
    otherwise one pass in corpus order, without augmentation (evaluation). `tasks`: only the rows of these tasks
    (DRIVER_TASKS for the driver); None: every row."""

    def __init__(self, root: str | Path, split: str = "train", columns: list[str] = DRIVER_COLUMNS,
                 batch_size: int = 8, seed: int = 0, augment_deg: float = 0.0, lidar_input: str = "pillars",
                 infinite: bool = True, start_batch: int = 0, rank: int = 0, world: int = 1, workers: int = 1,
                 tasks: tuple[int, ...] | None = None):
        self.root = root
        self.geometry = corpus_geometry(root, require_corpus(root))
        self.units = split_units(root, split, tasks)
        if len(self.units) < world:
            raise CorpusProblem(f"{root}: {split} has {len(self.units)} units of ≤{UNIT_ROWS} rows, fewer than "
                                f"the {world} ranks training on it")
        self.columns, self.batch_size, self.seed = list(columns), batch_size, seed
        self.augment_deg, self.lidar_input, self.infinite = augment_deg, lidar_input, infinite
        self.start_batch, self.rank, self.world = start_batch, rank, world
        # Every stream needs at least one unit, or the DataLoader's round robin (and resuming) breaks.
        # 0 workers: decode in the training process.
        self.workers = min(workers, len(self.units) // world)

    def rows(self) -> int:
        return sum(u.size for u in self.units)

    def _stream_units(self, stream: int, streams: int, epoch: int) -> list[Unit]:
        if not self.infinite:
            return self.units[stream::streams]
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.units))
        return [self.units[i] for i in order[stream::streams]]

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        workers = info.num_workers if info is not None else 1
        # The DataLoader asks its worker 0 first: on resume that must be the worker whose turn batch
        # `start_batch` is, so loader worker w plays the part of worker (w + start_batch) % workers.
        worker = ((info.id if info is not None else 0) + self.start_batch) % workers
        stream, streams = self.rank * workers + worker, self.world * workers
        # Batches this worker yielded before `start_batch` (global batch k comes from worker k % workers).
        skip_rows = max(0, -(-(self.start_batch - worker) // workers)) * self.batch_size
        pending: list[dict] = []
        epoch = 0
        cached: tuple = (None, None)
        while True:
            for unit in self._stream_units(stream, streams, epoch):
                n = unit.size
                if skip_rows >= n:
                    skip_rows -= n
                    continue
                key = (unit.shard, unit.row_group)
                if cached[0] != key:
                    shard = pq.ParquetFile(storage.open_input(unit.shard))
                    cached = (key, shard.read_row_group(unit.row_group, columns=self.columns))
                rows = unit.read(cached[1]).to_pylist()
                order = (np.random.default_rng([self.seed, epoch, unit.index]).permutation(n)
                         if self.infinite else np.arange(n))
                for j in order[skip_rows:]:
                    row = rows[j]
                    degrees = 0.0
                    if self.augment_deg and self.infinite:
                        rng = np.random.default_rng([self.seed, epoch, unit.index, int(j), 1])
                        degrees = float(rng.uniform(-self.augment_deg, self.augment_deg))
                    pending.append(decode_row(row, self.lidar_input, self.geometry, degrees))
                    if len(pending) == self.batch_size:
                        yield collate(pending)
                        pending = []
                skip_rows = 0
            epoch += 1
            if not self.infinite:
                if pending:
                    yield collate(pending)
                return


def make_loader(stream: CorpusStream) -> torch.utils.data.DataLoader:
    # Its own generator: a loader's iterator draws its base seed from torch's global RNG otherwise, and a resumed run
    # (which starts one after restoring that RNG) would draw other dropout masks than the run it continues.
    # Loader processes reading an object store are spawned, not forked: pyarrow's S3 client is not fork-safe.
    spawn = stream.workers and storage.is_remote(stream.root)
    return torch.utils.data.DataLoader(stream, batch_size=None, num_workers=stream.workers,
                                       prefetch_factor=4 if stream.workers else None,
                                       multiprocessing_context="spawn" if spawn else None,
                                       generator=torch.Generator().manual_seed(0))
