"""Model and training sizes: the `paper` preset carries the paper's constants (docs/design.md section 8), `tiny` trains
on one CPU core in minutes. Every field is a pd-train flag named after it (`--encoder.c1 32`, `--train.lr 1e-3`),
typed by the field, its help the field's comment: the dataclasses below are the one definition."""

from __future__ import annotations

import argparse
import ast
import inspect
import io
import math
import textwrap
import tokenize
from dataclasses import asdict, dataclass, field, fields, replace

from promptdrive.common.errors import BadValue


@dataclass(frozen=True)
class EncoderConfig:
    """The joint token encoder. Image input 3×160×704 (the three 60° views side by side); LiDAR as
    PointPillars-style pillars scattered on the 256×256 BEV grid (or the 2-channel TransFuser histogram)."""

    lidar_input: str = "pillars"  # "pillars" (PointPillars pillar features) or "bev" (2-channel histogram)
    pillar_channels: int = 33  # channels of the scattered pillar features (the paper's 33×256×256)
    c1: int = 72  # channels after the first conv block: image C1×40×176, LiDAR C1×64×64
    c2: int = 216  # channels after the second conv block: image C2×20×88, LiDAR C2×32×32
    fusion_width: int = 512  # cross-modal self-attention: 2 layers of this width and 4 heads after each block
    fusion_heads: int = 4  # heads of the cross-modal attention
    fusion_layers: int = 2  # cross-modal attention layers after each conv block (0: none)
    fusion_anchors: tuple = (5, 22, 8, 8)  # image rows, cols and LiDAR rows, cols the maps are pooled to for it
    # Width of the joint tokens: 2×2 patches of the stride-8 maps (16×16 input pixels) -> 10×44 + 16×16 tokens.
    token_dim: int = 512
    token_pool: int = 1  # average-pools the token grids by this factor (tiny: fewer tokens)
    encoder_layers: int = 4  # layers of the transformer encoder over the joint tokens
    encoder_heads: int = 8  # its heads (and the driving model's decoder's)
    dropout: float = 0.0  # in every transformer layer of the encoder and the driving model
    # The driver predicts waypoints as residuals over the speed held towards the target point, from normalised
    # measurements (False: absolute waypoints, raw speed, as checkpoints made before it).
    residual_prior: bool = False
    # The driver reads the last applied control (with residual_prior); false hides it (zeros): the copycat ablation.
    last_control_input: bool = True
    # The driver also predicts, from its tokens, what the expert reacts to: the cause of its speed (lane, follow,
    # red light, stop sign, ...) and whether a red or yellow light, a stop sign or a vehicle is close ahead;
    # auxiliary labels from the rows' facts (trained with train.affordance_weight), so that it learns to see them.
    affordance_head: bool = False
    # The driver also predicts the expert's target speed (a class over TARGET_SPEED_BINS, TransFuser++'s split of
    # speed from path) from its tokens, the command, the target point and how long the car has stood, never from its
    # speed or last control (so that a stop cannot predict its own continuation); the agent drives its path at that
    # speed (trained with train.target_speed_weight).
    target_speed_head: bool = False
    # The target-speed head reads how long the car has stood (the corpus's stood_s); false hides it (zeros).
    stood_input: bool = True


@dataclass(frozen=True)
class LMConfig:
    """The small causal decoder (ignored with --lm PATH, which takes a Hugging Face causal LM)."""

    vocab_size: int = 2000  # BPE vocabulary trained on the corpus text
    width: int = 512  # embedding width
    layers: int = 8  # decoder blocks
    heads: int = 8  # attention heads per block
    max_len: int = 1536  # text tokens + joint tokens


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation: AdamW, a linear warm-up, then a constant or cosine rate."""

    batch_size: int = 8  # rows per step and rank
    lr: float = 3e-4  # AdamW's learning rate after the warm-up
    weight_decay: float = 0.01  # AdamW's decoupled weight decay
    warmup_steps: int = 50  # steps of the linear warm-up from 0 to lr
    lr_schedule: str = "constant"  # after the warm-up: constant, or cosine (down to lr_final_share of lr)
    lr_final_share: float = 0.1  # the cosine's last rate, as a share of lr
    steps: int = 1000  # optimizer steps in all (a resumed run with more trains on)
    grad_clip: float = 1.0  # the gradients' largest global norm
    augment_deg: float = 20.0  # TransFuser's angular viewpoint augmentation, uniform in ±this
    checkpoint_every: int = 200  # steps between checkpoints (and validations)
    log_every: int = 10  # steps between lines of metrics.jsonl
    val_rows: int = 512  # validation rows evaluated at each checkpoint (0: the whole split)
    num_workers: int = 1  # DataLoader processes per rank (0: loading in the training process)
    rl_weight: float = 0.0  # λ in L = L_MLE + λ·L_rl (lm only)
    rl_samples: int = 2  # batch rows that get sampled actions and Monte Carlo rewards per step
    rl_rollouts: int = 2  # Monte Carlo completions per parameter position
    rl_clip: float = 0.2  # PPO ratio clip
    rl_max_new_tokens: int = 120  # tokens a completion samples at most (the 4 waypoints, 3 controls, digit by digit)
    rl_epochs: int = 4  # PPO update passes of the whole loss per batch and its sampled actions (the clip binds in 2+)
    waypoint_weight: float = 1.0  # the driver's loss: this × L1 of the valid waypoints
    control_weight: float = 0.5  # the driver's loss: + this × L1 of steer, throttle and brake
    uncertainty_weight: float = 0.1  # the driver's loss: + this × BCE of the uncertainty label, where a row has one
    # The driver's L1s (and the LM's MLE, per target token) count a keyframe row (the expert drives off from a
    # stop, or starts or stops braking) this many times (1: every row alike), against the copycat problem
    keyframe_weight: float = 1.0
    affordance_weight: float = 0.5  # the driver's loss, with encoder.affordance_head: + this × (CE + BCE) of its labels
    # The affordance flags' BCE counts a positive (a light, stop sign or lead close ahead) this many times: they are
    # rare beside the rows without one, and the guard needs them found (docs/evaluation.md, eighth step)
    affordance_positive_weight: float = 1.0
    target_speed_weight: float = 1.0  # the driver's loss, with encoder.target_speed_head: + this × CE of its class
    # The driver's L1s count a row where the expert's speed is bound by what it reacts to (a red or yellow light, a
    # stop sign, a yield, a lead: facts.cause) this many times (1: every row alike); with keyframe_weight, both
    reacting_weight: float = 1.0
    # fp32, or bf16 autocast (the trained weights, their gradients and AdamW stay fp32; a LoRA run holds its frozen
    # LM in bf16)
    precision: str = "fp32"
    gradient_checkpointing: bool = False  # lm: recompute each LM layer in the backward pass (less activation memory)
    # Shard weights, gradients and optimizer states over the torchrun ranks (torch FSDP2 fully_shard) instead of DDP
    fsdp: bool = False


@dataclass(frozen=True)
class LoRAConfig:
    """LoRA adapters (peft) on a Hugging Face LM (--lm PATH): the LM's own weights stay frozen; the adapters, the
    multi-modal projection and the joint token encoder train, and checkpoints hold only them."""

    rank: int = 0  # the adapters' rank r (0: no LoRA, the whole LM trains)
    alpha: float = 16.0  # the adapters' update is scaled by alpha / rank
    dropout: float = 0.05  # dropout on the adapters' input
    # Modules that get adapters: auto (peft's default for the architecture, else all-linear), all-linear, or module
    # names separated by commas (q_proj,v_proj)
    targets: str = "auto"


@dataclass(frozen=True)
class Preset:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    lm: LMConfig = field(default_factory=LMConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    lora: LoRAConfig = field(default_factory=LoRAConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Preset:
        enc = dict(d["encoder"])
        enc["fusion_anchors"] = tuple(enc["fusion_anchors"])
        # A checkpoint written before LoRA existed trained without it.
        return cls(EncoderConfig(**enc), LMConfig(**d["lm"]), TrainConfig(**d["train"]),
                   LoRAConfig(**d.get("lora", {})))

    def check(self) -> None:
        """Refuse sizes and settings that cannot train (BadValue naming the flag and what it needs)."""
        def need(ok: bool, key: str, value, what: str) -> None:
            if not ok:
                raise BadValue(f"{flag_of(key)} {value}: {what}")

        e, lm, t, lora = self.encoder, self.lm, self.train, self.lora
        for name in ("pillar_channels", "c1", "c2", "fusion_width", "fusion_heads", "token_dim", "token_pool",
                     "encoder_layers", "encoder_heads"):
            need(getattr(e, name) >= 1, f"encoder.{name}", getattr(e, name), "must be at least 1")
        need(e.fusion_layers >= 0, "encoder.fusion_layers", e.fusion_layers, "must be at least 0")
        need(e.fusion_width % e.fusion_heads == 0, "encoder.fusion_heads", e.fusion_heads,
             f"must divide {flag_of('encoder.fusion_width')} ({e.fusion_width})")
        need(e.token_dim % e.encoder_heads == 0, "encoder.encoder_heads", e.encoder_heads,
             f"must divide {flag_of('encoder.token_dim')} ({e.token_dim})")
        need(e.lidar_input in ("pillars", "bev"), "encoder.lidar_input", e.lidar_input, "expected pillars or bev")
        need(t.lr_schedule in ("constant", "cosine"), "train.lr_schedule", t.lr_schedule, "expected constant or cosine")
        need(0.0 <= e.dropout < 1.0, "encoder.dropout", e.dropout, "must be in [0, 1)")
        need(e.last_control_input or e.residual_prior, "encoder.last_control_input", e.last_control_input,
             f"the last control is read only with {flag_of('encoder.residual_prior')} true: nothing to hide")
        for name in ("vocab_size", "width", "layers", "heads", "max_len"):
            need(getattr(lm, name) >= 1, f"lm.{name}", getattr(lm, name), "must be at least 1")
        need(lm.width % lm.heads == 0, "lm.heads", lm.heads, f"must divide {flag_of('lm.width')} ({lm.width})")
        need(t.precision in ("fp32", "bf16"), "train.precision", t.precision, "expected fp32 or bf16")
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "rl_samples", "rl_rollouts",
                     "rl_max_new_tokens", "rl_epochs"):
            need(getattr(t, name) >= 1, f"train.{name}", getattr(t, name), "must be at least 1")
        need(t.val_rows >= 0, "train.val_rows", t.val_rows, "must be at least 0 (0: the whole split)")
        for name in ("num_workers", "warmup_steps"):
            need(getattr(t, name) >= 0, f"train.{name}", getattr(t, name), "must be at least 0")
        for name, low, high in (("lr", 0.0, 10.0), ("weight_decay", 0.0, 10.0), ("lr_final_share", 0.0, 1.0),
                                ("grad_clip", 0.0, 1e6), ("augment_deg", 0.0, 180.0), ("rl_weight", 0.0, 1e6),
                                ("rl_clip", 0.0, 10.0), ("waypoint_weight", 0.0, 1e6), ("control_weight", 0.0, 1e6),
                                ("uncertainty_weight", 0.0, 1e6), ("keyframe_weight", 1.0, 1e6),
                                ("affordance_weight", 0.0, 1e6), ("reacting_weight", 1.0, 1e6),
                                ("affordance_positive_weight", 1.0, 1e6)):
            v = getattr(t, name)
            strict = name in ("lr", "grad_clip", "rl_clip")
            ok = math.isfinite(v) and (v > low if strict else v >= low) and v <= high
            need(ok, f"train.{name}", v, f"must be a finite number in {'(' if strict else '['}{low}, {high}]")
        need(lora.rank >= 0, "lora.rank", lora.rank, "must be at least 0 (0: no LoRA)")
        need(math.isfinite(lora.alpha) and lora.alpha > 0, "lora.alpha", lora.alpha, "must be a number above 0")
        need(0.0 <= lora.dropout < 1.0, "lora.dropout", lora.dropout, "must be in [0, 1)")
        need(bool(lora.targets.strip(" ,")), "lora.targets", repr(lora.targets),
             "expected auto, all-linear or module names separated by commas")


_TINY_ENCODER = EncoderConfig(pillar_channels=8, c1=16, c2=32, fusion_width=64, fusion_heads=4, fusion_layers=1,
                              token_dim=64, token_pool=4, encoder_layers=2, encoder_heads=4, residual_prior=True)
_TINY_LM = LMConfig(vocab_size=600, width=128, layers=2, heads=4, max_len=768)  # tasks 2/3 rows reach ~540

PRESETS = {
    "paper": Preset(),
    # The documented CPU recipe for the driver (docs/training.md): the tiny network, 1000 steps of 16 rows with a
    # cosine schedule, about 15 minutes on two cores.
    "quick": Preset(
        encoder=_TINY_ENCODER, lm=_TINY_LM,
        train=TrainConfig(batch_size=16, lr=1e-3, warmup_steps=50, lr_schedule="cosine", steps=1000,
                          checkpoint_every=200, log_every=25, val_rows=1024),
    ),
    # The CPU recipe for a driver that drives (docs/evaluation.md, issue 22): the tiny network on recovery data
    # (pd-collect --perturb), keyframes weighted against the copycat problem, more rows than quick, one loader
    # process beside the training one; sized for about 40 minutes on two cores.
    "cpu": Preset(
        encoder=_TINY_ENCODER, lm=_TINY_LM,
        train=TrainConfig(batch_size=32, lr=1e-3, warmup_steps=50, lr_schedule="cosine", steps=1500,
                          checkpoint_every=250, log_every=25, val_rows=1024, keyframe_weight=3.0),
    ),
    "tiny": Preset(
        encoder=_TINY_ENCODER, lm=_TINY_LM,
        train=TrainConfig(batch_size=4, lr=1e-3, warmup_steps=5, steps=200, checkpoint_every=50, log_every=5),
    ),
}


# The preset's sections (Preset's fields) and the classes that define them.
SECTIONS = {f.name: f.default_factory for f in fields(Preset)}
# Short names of the fields set most often: the flags pd-train had before every field was one.
SHORT_FLAGS = {"train.steps": "--steps", "train.batch_size": "--batch-size", "train.lr": "--lr",
               "train.rl_weight": "--rl-weight", "train.num_workers": "--workers", "train.fsdp": "--fsdp"}
_KINDS = {"int": int, "float": float, "str": str, "bool": bool, "tuple": tuple}  # field annotations, as strings
_BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def flag_of(key: str) -> str:
    """The pd-train flag of a preset field: "encoder.c1" -> "--encoder.c1", "train.lr" -> "--lr"."""
    return SHORT_FLAGS.get(key, f"--{key}")


def field_comments(cls: type) -> dict[str, str]:
    """Each field's comment in the class's source: the one on its line, else the comment lines right above it."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):  # no source shipped (a frozen build): the flags go without their help
        return {}
    comments = {t.start[0]: t.string.lstrip("#").strip()
                for t in tokenize.generate_tokens(io.StringIO(source).readline) if t.type == tokenize.COMMENT}
    lines = source.splitlines()
    out = {}
    for node in ast.parse(source).body[0].body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        inline = [comments[n] for n in range(node.lineno, node.end_lineno + 1) if n in comments]
        above, n = [], node.lineno - 1
        while n in comments and lines[n - 1].lstrip().startswith("#"):
            above.insert(0, comments[n])
            n -= 1
        out[node.target.id] = " ".join(inline or above)
    return out


def _converter(kind: type, what: str):
    """Turns a flag's text into the field's type; argparse reports the ArgumentTypeError with the flag (exit 2)."""
    def convert(text: str):
        if kind is bool:
            if text.lower() not in _BOOLS:
                raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
            return _BOOLS[text.lower()]
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None

    convert.__name__ = kind.__name__
    return convert


def _shown(value) -> str:
    """A value as it is typed on the command line."""
    if isinstance(value, tuple):
        return " ".join(map(str, value))
    return str(value).lower() if isinstance(value, bool) else str(value)


def add_preset_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per preset field, in a group per section; a flag not given keeps the --preset's value."""
    for section, cls in SECTIONS.items():
        group = parser.add_argument_group(
            f"{section} settings ({cls.__name__}, trainer/presets.py)",
            "the default is the --preset's: each flag lists the presets' values (paper's are the dataclass's)")
        comments = field_comments(cls)
        for f in fields(cls):
            key = f"{section}.{f.name}"
            kind = _KINDS[f.type]
            one = type(f.default[0]) if kind is tuple else kind  # a tuple's items (fusion_anchors: ints)
            name = {int: "an int", float: "a float", str: "a string", bool: "true or false"}[one]
            values = ", ".join(f"{p} {_shown(getattr(getattr(preset, section), f.name))}"
                               for p, preset in PRESETS.items())
            typed = f"{len(f.default)} {one.__name__}s" if kind is tuple else one.__name__
            text = f"{comments.get(f.name, '')} [{typed}; {values}]".strip().replace("%", "%%")
            # A true-or-false flag given alone means true (--fsdp).
            nargs = len(f.default) if kind is tuple else "?" if kind is bool else None
            group.add_argument(f"--{key}", *([SHORT_FLAGS[key]] if key in SHORT_FLAGS else []), dest=key,
                               type=_converter(one, name), nargs=nargs, const=True if kind is bool else None,
                               default=argparse.SUPPRESS, metavar=one.__name__.upper(), help=text)


def preset_from_args(base: Preset, args: argparse.Namespace) -> Preset:
    """`base` with the fields whose flags were given (add_preset_flags) replaced."""
    given = vars(args)
    changed = {}
    for section, cls in SECTIONS.items():
        values = {f.name: tuple(given[k]) if isinstance(given[k], list) else given[k]
                  for f in fields(cls) if (k := f"{section}.{f.name}") in given}
        changed[section] = replace(getattr(base, section), **values)
    return replace(base, **changed)


def translate_set(argv: list[str]) -> tuple[list[str], list[str]]:
    """The deprecated `--set key=value` rewritten as the field's flag, so that the flags' types and checks apply;
    returns the arguments and the flags it became. An unknown key becomes a flag argparse refuses by name."""
    fields_by_key = {f"{s}.{f.name}": f for s, cls in SECTIONS.items() for f in fields(cls)}
    out, became = [], []
    items = iter(argv)
    for arg in items:
        if arg != "--set" and not arg.startswith("--set="):
            out.append(arg)
            continue
        item = arg[len("--set="):] if arg.startswith("--set=") else next(items, "")
        key, sep, raw = item.partition("=")
        if "." not in key:  # a bare field name, searched in every section
            key = next((k for k in fields_by_key if k.endswith(f".{key}")), key)
        target = fields_by_key.get(key)
        if not sep:
            values = []
        elif target is not None and _KINDS[target.type] is tuple:
            values = raw.split(",")  # --set wrote a tuple's items with commas
        else:
            values = [raw]
        out += [f"--{key}", *values]
        became.append(" ".join([f"--{key}", *values]))
    return out, became
