"""The training loop of `pd-train`: one process per GPU (or one CPU process), DistributedDataParallel under
torchrun (FSDP with --fsdp), checkpoints and resume, metrics as JSON lines and a plot of the loss curves.

    <out>/metrics.jsonl   {"step", "loss", ...} every log_every steps; {"step", "val_loss", ...} at checkpoints
    <out>/loss.png        the curves
    <out>/step-NNNNNN/    checkpoints, <out>/latest names the newest (see checkpoint.py)
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import pyarrow.parquet as pq
import torch
import torch.distributed as dist
from promptdrive.common import storage
from promptdrive.common.definitions import STOPPED_SPEED
from promptdrive.common.errors import BadValue, PromptDriveError
from promptdrive.common.outputs import OutputKind, atomic_path, claim_output, write_atomic
from promptdrive.datasets.format import open_corpus, verify_shards
from tqdm import tqdm

from . import checkpoint, rl, scale
from .data import (
    DRIVER_TASKS, LIGHT_AHEAD_M, LM_COLUMNS, CorpusStream, driver_columns, make_loader, require_corpus,
)
from .driver import DrivingModel, driver_loss
from .lm import (
    HFCausalLM, MultiModalLM, TextTokenizer, TinyCausalLM, load_hf_tokenizer, lm_source, train_tokenizer,
)
from .presets import Preset

METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "loss.png"
TOKENIZER_FILE = "tokenizer.json"
TITLES = {"loss": "loss", "waypoint_l1": "waypoint L1 [m]", "control_l1": "control L1", "mle": "LM cross-entropy",
          "rl": "L_rl (clipped PG)", "rl_reward": "MC reward [−m]", "uncertainty_bce": "uncertainty BCE"}


def _is_training_run(folder: Path) -> bool:
    return any((folder / name).exists() for name in ("latest", METRICS_FILE, TOKENIZER_FILE)) or any(
        (p / "state.json").is_file() for p in folder.glob("step-*"))


class TrainingDiverged(PromptDriveError):
    """The loss became inf or NaN: the settings (mostly the learning rate) do not train."""


TRAINING_RUN = OutputKind("training run", f"one holds latest, {METRICS_FILE} or step-*/state.json of pd-train",
                          _is_training_run)


@dataclass
class RunSpec:
    kind: str  # "driver" or "lm"
    data: Path
    out: Path
    preset: Preset
    preset_name: str = "tiny"
    seed: int = 0
    lm_path: str | None = None
    device: str | None = None
    quiet: bool = False
    verify_shards: bool = True  # sha256 of every shard against info.json before training (sizes are always checked)
    init_from: Path | None = None  # a driver's pd-train --out (or step folder) whose weights a new run starts from
    encoder_from: Path | None = None  # lm: a driver's pd-train --out (or step folder) whose encoder it starts from
    freeze_encoder: bool = False  # lm: keep that encoder as it is (it is not trained)


def training_mode(model: torch.nn.Module) -> None:
    """model.train(), but a frozen encoder (lm --freeze-encoder) stays in eval mode, as the driver left it."""
    model.train()
    if getattr(model, "frozen_encoder", False):
        model.encoder.eval()


def _dist(fsdp: bool = False) -> tuple[int, int, int]:
    """(rank, world, local rank); starts the process group under torchrun, and for FSDP on one process too (a
    group of one in this process, gloo on the CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend)
    elif fsdp and not dist.is_initialized():
        dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1)
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def stream_tasks(kind: str) -> tuple[int, ...] | None:
    """The tasks whose rows a model trains on: the driver task 1's (it reads no language), the LM every row (the
    task is in its prompt)."""
    return DRIVER_TASKS if kind == "driver" else None


def stream_columns(spec) -> list[str]:
    """The corpus columns a model trains on."""
    return LM_COLUMNS if spec.kind == "lm" else driver_columns(spec.preset.encoder, spec.preset.train)


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def corpus_texts(data: Path, split: str = "train"):
    """system + prompt + target of every row of a split, streamed (for training the tokenizer)."""
    info = open_corpus(data)
    for shard in info.shards:
        if shard["split"] != split:
            continue
        for rb in pq.ParquetFile(Path(data) / shard["path"]).iter_batches(columns=["system", "prompt", "target"]):
            d = rb.to_pydict()
            yield from (f"{s}\n{p}\n{t}" for s, p, t in zip(d["system"], d["prompt"], d["target"]))


def build_model(spec: RunSpec, tokenizer: TextTokenizer | None) -> tuple[torch.nn.Module, dict | None]:
    """The model to train, and what state.json records of its LoRA adapters (None without)."""
    if spec.kind == "driver":
        return DrivingModel(spec.preset.encoder), None
    cfg, lora = spec.preset.train, spec.preset.lora
    # A LoRA run's frozen LM needs no fp32 master copy: it is loaded in bf16 under --train.precision bf16.
    dtype = torch.bfloat16 if lora.rank and cfg.precision == "bf16" else torch.float32
    lm = (HFCausalLM(spec.lm_path, tokenizer, dtype) if spec.lm_path
          else TinyCausalLM(spec.preset.lm, len(tokenizer)))
    if cfg.gradient_checkpointing:
        lm.enable_gradient_checkpointing()
    model = MultiModalLM(spec.preset.encoder, lm, tokenizer)
    return model, scale.apply_lora(model, lora) if lora.rank else None


def make_optimizer(model: torch.nn.Module, cfg) -> torch.optim.Optimizer:
    """AdamW on what trains (with LoRA: the adapters, the projection and the encoder)."""
    return torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.lr,
                             weight_decay=cfg.weight_decay)


def lm_tokenizer(spec: RunSpec, rank: int) -> TextTokenizer:
    """The LM's tokenizer: the HF model's own, or a BPE trained on the corpus (once, by rank 0) and kept in --out."""
    if spec.lm_path:
        return load_hf_tokenizer(spec.lm_path)
    path = spec.out / TOKENIZER_FILE
    if rank == 0 and not path.is_file():
        tok = train_tokenizer(corpus_texts(spec.data), spec.preset.lm.vocab_size)
        with atomic_path(path) as tmp:
            tok.save(str(tmp))
    if dist.is_initialized():
        dist.barrier()
    return TextTokenizer.load(path)


def train(spec: RunSpec) -> dict:
    """Trains to `spec.preset.train.steps`, resuming from the newest checkpoint in `spec.out`; returns the last
    metrics."""
    cfg = spec.preset.train
    rank, world, local = _dist(cfg.fsdp)
    try:
        return _train(spec, rank, world, local)
    finally:
        if dist.is_initialized():  # also after an error: a later run in this process starts its own group
            dist.destroy_process_group()


def _train(spec: RunSpec, rank: int, world: int, local: int) -> dict:
    return _Training(spec, rank, world, local).run()


class _Window:
    """The sums over the steps since the last metrics line (this rank's batches)."""

    def __init__(self) -> None:
        self.reset(time.perf_counter())

    def reset(self, now: float) -> None:
        self.start, self.samples, self.steps, self.sums = now, 0, 0, {}

    def add(self, samples: int, loss: torch.Tensor, parts: dict) -> None:
        self.samples += samples
        self.steps += 1
        for key, value in {"loss": float(loss.detach()), **parts}.items():
            self.sums[key] = self.sums.get(key, 0.0) + value


class _Training:
    """One pd-train run, step by step. The steps run in the order the run depends on: the seeds are set before
    the model is built, and the random draws, torch operations and writes keep their order across resumes."""

    def __init__(self, spec: RunSpec, rank: int, world: int, local: int):
        self.spec, self.cfg, self.rank, self.world = spec, spec.preset.train, rank, world
        self.device = torch.device(spec.device or (f"cuda:{local}" if torch.cuda.is_available() else "cpu"))
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        self._claim_output()
        self.info = require_corpus(spec.data)  # fails first on a missing or foreign corpus
        verify_shards(spec.data, self.info, hashes=spec.verify_shards, splits=("train", "validation"))
        self.ckpt, self.state = self._resume_point()
        self._build_model()
        self._build_optimizer()
        self.metrics_path = spec.out / METRICS_FILE
        if rank == 0:
            _truncate_metrics(self.metrics_path, self.step)
        ddp = world > 1 and not self.cfg.fsdp
        self.net = torch.nn.parallel.DistributedDataParallel(self.model) if ddp else self.model
        self._open_stream()

    # --- setting up ---------------------------------------------------------------------------------------------

    def _claim_output(self) -> None:
        spec = self.spec
        model = lm_source(spec.lm_path).folder if spec.lm_path else None
        spec.out = claim_output(spec.out, TRAINING_RUN, {"corpus (--data)": spec.data, "model (--lm)": model})
        spec.out.mkdir(parents=True, exist_ok=True)
        if self.rank == 0:
            for name in checkpoint.remove_litter(spec.out):
                if not spec.quiet:
                    print(f"pd-train: removed {name}, left by a run that was killed", file=sys.stderr)

    def _resume_point(self) -> tuple[Path | None, dict | None]:
        """The newest checkpoint in --out and its state.json (None, None for a new run)."""
        spec = self.spec
        ckpt = checkpoint.latest(spec.out)
        if ckpt is None:
            return None, None
        state = checkpoint.read_state(ckpt)
        checkpoint.check_compatible(ckpt, state, {"kind": spec.kind, "preset": spec.preset.to_dict(),
                                                  "lm_path": spec.lm_path})
        return ckpt, state

    def _build_model(self) -> None:
        spec = self.spec
        torch.manual_seed(spec.seed)
        tokenizer = lm_tokenizer(spec, self.rank) if spec.kind == "lm" else None
        model, self.lora = build_model(spec, tokenizer)
        self.model = model.to(self.device)
        self.generator = torch.Generator().manual_seed(spec.seed + 1000 * self.rank)
        self.init_from = self._initial_weights() if self.ckpt is None and spec.init_from is not None else None
        self.encoder_from = self._driver_encoder()
        if self.rank == 0 and not spec.quiet and spec.kind == "lm":
            print(f"pd-train: {memory_line(spec, self.model, self.world)}", file=sys.stderr)

    def _initial_weights(self) -> dict:
        """A new run's weights from another driver's checkpoint (DAgger's next iteration fine-tunes the last);
        the model sizes must be this run's. Returns what state.json records of it."""
        spec = self.spec
        if spec.kind != "driver":
            raise checkpoint.CheckpointProblem(f"--init-from {spec.init_from}: only a driver starts from a checkpoint")
        path = checkpoint.latest(spec.init_from) or Path(spec.init_from)
        if not (path / "state.json").is_file():
            raise checkpoint.CheckpointProblem(f"--init-from {spec.init_from}: no pd-train checkpoint there")
        state = checkpoint.read_state(path)
        checkpoint.check_compatible(path, state, {"kind": spec.kind, "preset": spec.preset.to_dict(),
                                                  "lm_path": spec.lm_path})
        rng = torch.get_rng_state()
        checkpoint.load(path, self.model, None, None)
        torch.set_rng_state(rng)  # the run's own draws, not the checkpoint's
        return {"path": str(path), "model_sha256": state["files"]["model.safetensors"], "step": state["step"]}

    def _driver_encoder(self) -> dict | None:
        """lm --encoder-from: a new run's joint token encoder from a trained driver's (the paper trains the driving
        model first and prompts its joint tokens), frozen with --freeze-encoder. A resumed run keeps what it
        started with (its checkpoint holds the weights) and refuses other flags. Returns what state.json records."""
        spec = self.spec
        wants = (None if spec.encoder_from is None else str(spec.encoder_from), spec.freeze_encoder)
        if wants != (None, False) and spec.kind != "lm":
            raise checkpoint.CheckpointProblem("--encoder-from / --freeze-encoder: only an lm starts from a driver's "
                                               "encoder")
        if self.state is not None:  # resumed: the same source and freezing as the run that wrote the checkpoint
            record = self.state.get("encoder_from")
            had = (None, False) if record is None else (record["given"], record["frozen"])
            if wants != had:
                raise checkpoint.CheckpointProblem(
                    f"{self.ckpt}: resuming needs the --encoder-from and --freeze-encoder it started with "
                    f"({had[0]!r}, frozen {had[1]}); start a new --out for others")
            if record is None:
                return None
        elif spec.encoder_from is None:
            if spec.freeze_encoder:
                raise checkpoint.CheckpointProblem("--freeze-encoder needs --encoder-from DRIVER (a trained encoder)")
            return None
        else:
            path = checkpoint.latest(spec.encoder_from) or Path(spec.encoder_from)
            if not (path / "state.json").is_file():
                raise checkpoint.CheckpointProblem(f"--encoder-from {spec.encoder_from}: no pd-train checkpoint there")
            state = checkpoint.read_state(path)
            if state.get("kind") != "driver":
                raise checkpoint.CheckpointProblem(f"--encoder-from {spec.encoder_from}: a {state.get('kind')} "
                                                   "checkpoint; expected a pd-train driver")
            theirs = json.loads(json.dumps(asdict(Preset.from_dict(state["preset"]).encoder)))
            ours = json.loads(json.dumps(asdict(spec.preset.encoder)))
            differ = [f"{k} ({v} there, {ours.get(k)} here)" for k, v in theirs.items() if ours.get(k) != v]
            if differ:
                raise checkpoint.CheckpointProblem(f"--encoder-from {spec.encoder_from}: its encoder is not this "
                                                   f"lm's: {', '.join(differ)}; give the lm the driver's --encoder.* "
                                                   "sizes (or the same --preset)")
            weights = checkpoint.verified_weights(path, state)
            encoder = {k.removeprefix("encoder."): v for k, v in weights.items() if k.startswith("encoder.")}
            self.model.encoder.load_state_dict(encoder, strict=True)
            record = {"given": str(spec.encoder_from), "path": str(path), "step": state["step"], "frozen":
                      spec.freeze_encoder, "model_sha256": state["files"]["model.safetensors"]}
        if spec.freeze_encoder:
            for p in self.model.encoder.parameters():
                p.requires_grad_(False)
            self.model.frozen_encoder = True  # training_mode keeps it in eval mode: its norms' statistics stay
        return record

    def _build_optimizer(self) -> None:
        """The optimiser, and on resume the checkpoint's weights, optimiser state, generator and step."""
        cfg, ckpt, model = self.cfg, self.ckpt, self.model
        if cfg.fsdp:
            # The whole weights are loaded before sharding; the optimizer is built on the shards, then restored.
            if ckpt is not None:
                checkpoint.load(ckpt, model, None, self.generator)
            scale.shard(model)
            self.optimizer = make_optimizer(model, cfg)
            if ckpt is not None:
                scale.load_sharded_optimizer(model, self.optimizer, checkpoint.read_optimizer(ckpt))
        else:
            self.optimizer = make_optimizer(model, cfg)
            if ckpt is not None:
                checkpoint.load(ckpt, model, self.optimizer, self.generator)
        self.step = 0
        if ckpt is not None:
            self.step = self.state["step"]
            for group in self.optimizer.param_groups:  # training settings may change on resume
                group["lr"], group["weight_decay"] = cfg.lr, cfg.weight_decay

    def _open_stream(self) -> None:
        """The train stream from the run's position, and what state.json records of the run."""
        spec, cfg, info = self.spec, self.cfg, self.info
        tasks = stream_tasks(spec.kind)
        self.stream = CorpusStream(spec.data, "train", stream_columns(spec),
                                   cfg.batch_size, spec.seed, cfg.augment_deg if spec.kind == "driver" else 0.0,
                                   spec.preset.encoder.lidar_input, start_batch=self.step, rank=self.rank,
                                   world=self.world, workers=cfg.num_workers, tasks=tasks)
        self.has_val = info.counts.get("validation", 0) > 0
        # What the stream's position depends on: a resume must keep them, or it would read other rows.
        position = {"batch_size": cfg.batch_size, "world": self.world, "loader_workers": self.stream.workers,
                    "seed": spec.seed, "data": str(spec.data), "tasks": list(tasks) if tasks else None}
        if self.state is not None:
            # A checkpoint from before `tasks` was recorded streamed task-1 rows only: no corpus held others.
            changed = [f"{k} {self.state.get(k)!r} there, {v!r} here" for k, v in position.items()
                       if self.state.get(k, v if k == "tasks" else None) != v]
            if changed:
                raise checkpoint.CheckpointProblem(
                    f"{self.ckpt}: resuming needs the same data stream as the run that wrote it "
                    f"({'; '.join(changed)}); keep --data, --batch-size, --workers, --seed and the number of ranks, "
                    "or start a new --out")
        self.run_state = {
            "kind": spec.kind, "preset": spec.preset.to_dict(), "preset_name": spec.preset_name,
            "lm_path": spec.lm_path, **position, "corpus_version": info.version, "lora": self.lora,
            "corpus_source": info.source_run,
            # The geometry the model was trained on: agents decode by it and map live commands by its vocabulary.
            "geometry": {"sensors": info.sensors, "bev_grid": info.bev_grid, "commands": info.commands},
            # The templates its prompts were rendered from: an agent that renders others is refused.
            "templates": info.templates}
        if self.state is not None and "init_from" in self.state:
            self.run_state["init_from"] = self.state["init_from"]  # a resumed run started from it too
        elif self.init_from is not None:
            self.run_state["init_from"] = self.init_from
        if self.encoder_from is not None:
            self.run_state["encoder_from"] = self.encoder_from

    # --- the loop -----------------------------------------------------------------------------------------------

    def run(self) -> dict:
        """Trains to train.steps; returns the last metrics."""
        spec, cfg = self.spec, self.cfg
        last: dict = {"step": self.step}
        bar = tqdm(total=cfg.steps, initial=self.step, unit="step", desc=f"pd-train {spec.kind}", file=sys.stderr,
                   disable=spec.quiet or self.rank != 0, dynamic_ncols=True)
        window = _Window()
        training_mode(self.model)
        if (self.rank == 0 or cfg.fsdp) and self.state is None:  # a sharded model's probe is a collective
            check_memory(spec, self.model, self.device, self.stream.lidar_input)
        loader = iter(make_loader(self.stream))
        while self.step < cfg.steps:
            batch = _to(next(loader), self.device)
            loss, parts = self._train_step(batch)
            self.step += 1
            window.add(len(batch["sample_id"]) * self.world, loss, parts)
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                last = self._log(window)
            if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps:
                self._checkpoint(last)
        bar.close()
        if self.rank == 0:
            plot_metrics(self.metrics_path, spec.out / PLOT_FILE)
        return last

    def _train_step(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """One update on the batch (and the PPO passes after it); the loss and its parts."""
        cfg, optimizer = self.cfg, self.optimizer
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(cfg, self.step)
        with scale.autocast(self.device, cfg.precision):
            if self.spec.kind == "driver":
                loss, parts, rollouts = self._driver_loss(batch)
            else:
                loss, parts, rollouts = self._lm_loss(batch)
        if not torch.isfinite(loss):
            raise TrainingDiverged(f"step {self.step + 1}: loss is {float(loss)}; lower --lr (now {cfg.lr})")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        optimizer.step()
        if rollouts and cfg.rl_epochs > 1:
            parts.update(ppo_passes(self.net, self.model, batch, rollouts, cfg, optimizer, self.device))
        return loss, parts

    def _driver_loss(self, batch: dict) -> tuple[torch.Tensor, dict, list]:
        cfg = self.cfg
        out = {k: v.float() for k, v in self.net(batch).items()}
        loss, parts = driver_loss(out, batch, cfg.waypoint_weight, cfg.control_weight, cfg.uncertainty_weight,
                                  cfg.keyframe_weight, cfg.affordance_weight, cfg.reacting_weight,
                                  cfg.target_speed_weight, cfg.affordance_positive_weight)
        return loss, parts, []

    def _lm_loss(self, batch: dict) -> tuple[torch.Tensor, dict, list]:
        """L_MLE, plus λ·L_rl on sampled rollouts with train.rl_weight."""
        cfg, model = self.cfg, self.model
        loss, aux = self.net(batch, cfg.keyframe_weight)
        parts = {"mle": float(loss.detach())}
        rollouts = []
        if cfg.rl_weight > 0:
            rollouts = rl.sample_rollouts(model, batch, aux, cfg.rl_samples, cfg.rl_rollouts, cfg.rl_max_new_tokens,
                                          self.generator)
            if not rollouts and self.world > 1:
                rollouts = [rl.null_rollout(model, batch)]  # the other ranks' passes wait for this one's
            rl_term, rl_parts = rl.rollout_loss(model, rollouts, aux["joint"], [r.row for r in rollouts],
                                                cfg.rl_clip)
            loss = loss + cfg.rl_weight * rl_term
            rl_parts.pop("rl_clip_fraction")  # 0 on the first pass: the ratio is 1
            parts.update(rl_parts, rl=float(rl_term.detach()))
        return loss, parts, rollouts

    def _log(self, window: _Window) -> dict:
        """The window's metrics line (written by rank 0), and a new window."""
        now = time.perf_counter()
        # Means over the steps since the last line (this rank's batches).
        last = {"step": self.step, **{k: v / window.steps for k, v in window.sums.items()},
                "lr": self.optimizer.param_groups[0]["lr"],
                "samples_per_s": window.samples / max(now - window.start, 1e-9)}
        window.reset(now)
        if self.rank == 0:
            _append_metrics(self.metrics_path, last)
        return last

    def _checkpoint(self, last: dict) -> None:
        """Validation (into `last` and the metrics), then the checkpoint."""
        if self.has_val:
            val = evaluate(self.spec, self.model, self.device, self.stream.lidar_input)
            last.update(val)
            if self.rank == 0:
                _append_metrics(self.metrics_path, {"step": self.step, **val})
        gathered = scale.gather_state(self.model, self.optimizer) if self.cfg.fsdp else None  # a collective
        if self.rank == 0:
            checkpoint.save(self.spec.out, self.step, self.model, self.optimizer, self.run_state, self.generator,
                            gathered)
        if self.world > 1:
            dist.barrier()


def ppo_passes(net: torch.nn.Module, model: MultiModalLM, batch: dict, rollouts: list, cfg,
               optimizer: torch.optim.Optimizer, device: torch.device) -> dict:
    """The update passes after the first on the same batch and sampled actions (train.rl_epochs in all), each on
    the whole loss L_MLE + λ·L_rl (the MLE term keeps the text the LM writes while the surrogate moves its numbers);
    the ratio is now the updated policy's to the sampling one's. Returns the last pass's clip share."""
    for _ in range(cfg.rl_epochs - 1):
        with scale.autocast(device, cfg.precision):
            mle, aux = net(batch, cfg.keyframe_weight)
            term, stats = rl.rollout_loss(model, rollouts, aux["joint"], [r.row for r in rollouts], cfg.rl_clip)
            loss = mle + cfg.rl_weight * term
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
    return {"rl_clip_fraction": stats["rl_clip_fraction"]}


def sequence_length(spec: RunSpec, model: MultiModalLM, rows: int = 64) -> int:
    """The longest sequence (joint tokens, text and EOS) of the first `rows` train rows: what the memory estimate
    takes for a batch's length (the text columns only are read)."""
    info = open_corpus(spec.data)
    shard = next(s for s in info.shards if s["split"] == "train")
    table = pq.ParquetFile(storage.open_input(storage.join(spec.data, shard["path"]))).read_row_group(
        0, columns=["system", "prompt", "target"])
    d = table.slice(0, rows).to_pydict()
    return max(len(model.context_ids(s, p)) + len(model.tokenizer.encode(t)[0]) + 1
               for s, p, t in zip(d["system"], d["prompt"], d["target"]))


def memory_line(spec: RunSpec, model: MultiModalLM, world: int) -> str:
    """The estimate of what training takes per GPU (scale.estimate_memory), as pd-train prints it."""
    cfg = spec.preset.train
    frozen, trained = scale.parameter_counts(model)
    seq = sequence_length(spec, model)
    shards = world if cfg.fsdp else 1
    estimate = scale.estimate_memory(frozen, trained, scale.LMShape.of(model.lm), cfg.batch_size, seq,
                                     cfg.precision, shards, cfg.gradient_checkpointing)
    return scale.describe_estimate(estimate, frozen, trained, cfg.precision, spec.preset.lora.rank, shards,
                                   cfg.batch_size, seq, cfg.gradient_checkpointing)


@torch.no_grad()
def evaluate(spec: RunSpec, model: torch.nn.Module, device: torch.device, lidar_input: str) -> dict:
    """Validation metrics (corpus order, no augmentation) over the first `train.val_rows` rows (0: all). For the
    driver: the loss and its parts, and the waypoint L1 of the model beside the trivial baselines' on the same rows
    (mean absolute coordinate error over the rows with valid waypoints: `val_waypoint_l1`,
    `val_baseline_cv_straight_l1`, `val_baseline_cv_route_l1`, `val_baseline_cv_target_l1`, `val_baseline_stop_l1`),
    and the uncertainty head's precision and recall at 0.5 over the rows with an error label
    (`val_uncertainty_precision`, `val_uncertainty_recall`, `val_uncertainty_rows`; None without labelled rows,
    or without a predicted or a true error)."""
    cfg = spec.preset.train
    stream = CorpusStream(spec.data, "validation", stream_columns(spec),
                          cfg.batch_size, spec.seed, 0.0, lidar_input, infinite=False, workers=0,
                          tasks=stream_tasks(spec.kind))
    model.eval()
    totals: dict = {}
    sums: dict = {}
    n = rows = valid_rows = 0
    hits = {"tp": 0, "fp": 0, "fn": 0, "labelled": 0}
    # the affordance head's, if any
    seen = {"cause_right": 0, "cause_rows": 0, "light_m_error": 0.0}
    flagged = {name: {"tp": 0, "fp": 0, "fn": 0} for name in ("light_ahead", "stop_sign")}  # the first two flags
    # the target-speed head's, if any: its error, and at a standstill whether it goes where the expert goes or holds
    speeds = {"error": 0.0, "rows": 0, "go": 0, "go_right": 0, "hold": 0, "hold_wrong": 0}
    for batch in stream:
        if cfg.val_rows and rows >= cfg.val_rows:
            break
        batch = _to(batch, device)
        rows += len(batch["sample_id"])
        if spec.kind == "driver":
            with scale.autocast(device, cfg.precision):
                out = {k: v.float() for k, v in model(batch).items()}
            # Unweighted: validation figures compare across keyframe weights.
            loss, parts = driver_loss(out, batch, cfg.waypoint_weight, cfg.control_weight, cfg.uncertainty_weight,
                                      affordance_weight=cfg.affordance_weight,
                                      target_speed_weight=cfg.target_speed_weight)
            labelled = batch["uncertainty"] >= 0
            said, truth = out["uncertainty_logit"][labelled] > 0, batch["uncertainty"][labelled] > 0.5  # p >= 0.5
            hits["tp"] += int((said & truth).sum())
            hits["fp"] += int((said & ~truth).sum())
            hits["fn"] += int((~said & truth).sum())
            hits["labelled"] += int(labelled.sum())
            if "cause_logits" in out:
                known, light = batch["cause"] >= 0, batch["affordances"][:, 0] > 0.5
                seen["cause_right"] += int((out["cause_logits"].argmax(1) == batch["cause"])[known].sum())
                seen["cause_rows"] += int(known.sum())
                for k, counts in enumerate(flagged.values()):
                    said, truth = out["affordance_logits"][:, k] > 0, batch["affordances"][:, k] > 0.5
                    counts["tp"] += int((said & truth).sum())
                    counts["fp"] += int((said & ~truth & (batch["affordances"][:, k] >= 0)).sum())
                    counts["fn"] += int((~said & truth).sum())
                seen["light_m_error"] += float((out["affordance_distances"][:, 0] - batch["affordance_distances"][:, 0])
                                               .abs()[light].sum()) * LIGHT_AHEAD_M
            if "target_speed_logits" in out:
                count_target_speeds(speeds, out, batch)
            valid = batch["waypoints_valid"] > 0
            valid_rows += int(valid.sum())
            speed = batch["speed"][:, None]
            steps = torch.arange(1, 5, device=device, dtype=torch.float32)[None] * 0.5 * speed
            preds = {"waypoint_l1": out["waypoints"], "baseline_stop_l1": torch.zeros_like(out["waypoints"]),
                     "baseline_cv_straight_l1": torch.stack([steps, torch.zeros_like(steps)], -1),
                     "baseline_cv_target_l1": batch["prior"]}
            if "route_prior" in batch:
                preds["baseline_cv_route_l1"] = batch["route_prior"]
            for key, pred in preds.items():
                err = (pred - batch["waypoints"]).abs().mean((1, 2))
                sums[key] = sums.get(key, 0.0) + float(err[valid].sum())
            parts.pop("waypoint_l1", None)
        else:
            with scale.autocast(device, cfg.precision):
                loss, _ = model(batch)
            parts = {}
        for key, v in {"loss": float(loss), **parts}.items():
            totals[key] = totals.get(key, 0.0) + v
        n += 1
    training_mode(model)
    out = {f"val_{k}": v / max(n, 1) for k, v in totals.items()}
    out.update({f"val_{k}": v / max(valid_rows, 1) for k, v in sums.items()})
    if spec.kind == "driver":
        out["val_rows"] = valid_rows
        out.update(uncertainty_scores(hits))
        if seen["cause_rows"]:
            out["val_cause_accuracy"] = seen["cause_right"] / seen["cause_rows"]
            for name, c in flagged.items():  # p >= 0.5
                out[f"val_{name}_recall"] = c["tp"] / (c["tp"] + c["fn"]) if c["tp"] + c["fn"] else None
                out[f"val_{name}_precision"] = c["tp"] / (c["tp"] + c["fp"]) if c["tp"] + c["fp"] else None
            lights = flagged["light_ahead"]["tp"] + flagged["light_ahead"]["fn"]
            # [m] where a red or yellow light is close ahead: the error of the head's distance to its stop line
            out["val_light_distance_error_m"] = seen["light_m_error"] / lights if lights else None
        if speeds["rows"]:
            out["val_target_speed_error_mps"] = speeds["error"] / speeds["rows"]
            # standing rows: where the expert's target is to go (>= 1 m/s), the share the head's plan goes; where it
            # holds (< BRAKE_SPEED), the share it goes anyway
            out["val_standing_go_recall"] = speeds["go_right"] / speeds["go"] if speeds["go"] else None
            out["val_standing_false_go"] = speeds["hold_wrong"] / speeds["hold"] if speeds["hold"] else None
    return out


def count_target_speeds(counts: dict, out: dict, batch: dict) -> None:
    """Adds a batch's target-speed figures to `counts` (validate's `speeds`)."""
    from promptdrive.common.controller import BRAKE_SPEED

    from .driver import HOLD_SHARE, target_speed_of

    speed, hold = target_speed_of(out["target_speed_logits"])
    label = batch["target_speed"]
    counts["error"] += float((speed - label).abs().sum())
    counts["rows"] += len(label)
    goes = (hold < HOLD_SHARE) & (speed >= BRAKE_SPEED)
    standing = batch["speed"] < STOPPED_SPEED
    go, held = standing & (label >= 1.0), standing & (label < BRAKE_SPEED)
    counts["go"] += int(go.sum())
    counts["go_right"] += int((go & goes).sum())
    counts["hold"] += int(held.sum())
    counts["hold_wrong"] += int((held & goes).sum())


def uncertainty_scores(hits: dict) -> dict:
    """Precision and recall of the uncertainty head from its counts over the labelled rows (None where undefined:
    no labelled row, no predicted error for the precision, no true error for the recall)."""
    tp, fp, fn, labelled = hits["tp"], hits["fp"], hits["fn"], hits["labelled"]
    return {"val_uncertainty_rows": labelled,
            "val_uncertainty_precision": tp / (tp + fp) if labelled and tp + fp else None,
            "val_uncertainty_recall": tp / (tp + fn) if labelled and tp + fn else None}


def read_metrics(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _append_metrics(path: Path, row: dict) -> None:
    row = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in row.items()}  # strict JSON
    with open(path, "a") as f:
        f.write(json.dumps(row, sort_keys=True) + "\n")


def _truncate_metrics(path: Path, step: int) -> None:
    """On resume, forget what was logged after the checkpoint (those steps run again)."""
    rows = [r for r in read_metrics(path) if r["step"] <= step]
    write_atomic(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))


def plot_metrics(path: Path, png: Path) -> None:
    """Training and validation losses against the step, one panel per quantity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(path)
    keys = [k for k in ("loss", "waypoint_l1", "control_l1", "mle", "rl", "rl_reward") if any(k in r for r in rows)]
    if not keys:
        return
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.2), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for name, label in ((key, "train"), (f"val_{key}", "validation")):
            pts = [(r["step"], r[name]) for r in rows if r.get(name) is not None]
            if pts:
                ax.plot(*zip(*pts), marker="." if label == "validation" else None, label=label)
        if key == "waypoint_l1":  # the trivial baselines on the same validation rows ("stop" is far off the scale)
            for name in ("cv_straight", "cv_route", "cv_target"):
                pts = [(r["step"], r[f"val_baseline_{name}_l1"]) for r in rows if f"val_baseline_{name}_l1" in r]
                if pts:
                    ax.plot(*zip(*pts), linestyle="--", linewidth=1, label=f"baseline {name}")
        ax.set_xlabel("step")
        ax.set_title(TITLES.get(key, key))
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend()
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


PROBE_ROWS = 2  # rows of the batch that measures what one row costs in memory
ACTIVATION_FACTOR = 3  # a row costs at least this many times its input tensors (activations and gradients)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _available_bytes(device: torch.device) -> int | None:
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        with open("/proc/meminfo") as f:
            fields = dict(line.split(":", 1) for line in f)
        return int(fields["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None


def check_memory(spec: RunSpec, model: torch.nn.Module, device: torch.device, lidar_input: str) -> None:
    """Fail early, with the estimate, when a batch of train.batch_size rows would not fit: one forward and backward
    pass on PROBE_ROWS rows measures what a row costs (resident memory on the CPU, allocated memory on a GPU), and
    the batch's estimate is compared with what the machine has available. No weights change."""
    batch_size = spec.preset.train.batch_size
    available = _available_bytes(device)
    if available is None or batch_size <= PROBE_ROWS:
        return
    probe = CorpusStream(spec.data, "train", stream_columns(spec), PROBE_ROWS,
                         spec.seed, 0.0, lidar_input, infinite=False, workers=0, tasks=stream_tasks(spec.kind))
    batch = _to(next(iter(probe)), device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
    else:
        before = _rss_bytes()
    t = spec.preset.train
    with scale.autocast(device, t.precision):
        if spec.kind == "driver":
            out = {k: v.float() for k, v in model(batch).items()}
            loss, _ = driver_loss(out, batch, t.waypoint_weight, t.control_weight, t.uncertainty_weight,
                                  t.keyframe_weight, t.affordance_weight, t.reacting_weight, t.target_speed_weight,
                                  t.affordance_positive_weight)
        else:
            loss, _ = model(batch)
    loss.backward()
    used = (torch.cuda.max_memory_allocated(device) if device.type == "cuda" else _rss_bytes()) - before
    model.zero_grad(set_to_none=True)
    # The resident memory may not grow (the allocator reuses what it holds): never estimate a row below its
    # input tensors times ACTIVATION_FACTOR.
    inputs = sum(v.numel() * v.element_size() for v in batch.values() if isinstance(v, torch.Tensor)) / PROBE_ROWS
    per_row = max(max(used, 0) / PROBE_ROWS, ACTIVATION_FACTOR * inputs)
    need = per_row * batch_size
    if per_row > 0 and need > 0.9 * available:
        fits = max(1, int(0.9 * available / per_row))
        raise BadValue(f"--batch-size {batch_size}: needs about {need / 2**30:.1f} GiB ({per_row / 2**20:.0f} MiB "
                       f"a row, measured on {PROBE_ROWS}), {available / 2**30:.1f} GiB available on {device}; "
                       f"about {fits} rows fit")


def learning_rate(cfg, step: int) -> float:
    """A linear warm-up over warmup_steps, then constant or a cosine down to lr_final_share·lr at the last step."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return cfg.lr
    done = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    floor = cfg.lr * cfg.lr_final_share
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, done)))
