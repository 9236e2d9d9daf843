"""What the paper's LM sizes (Vicuna 7B/13B/33B) need: bf16 autocast, gradient checkpointing, LoRA adapters
(peft), FSDP sharding (torch's fully_shard) and the memory estimate pd-train prints before it trains.

- `--train.precision bf16`: the forward and backward passes under bf16 autocast; the weights that train, their
  gradients and AdamW's moments stay fp32. A LoRA run also holds its frozen LM in bf16 (2 bytes a parameter).
- `--lora.rank R`: adapters on the HF LM's target modules; the LM's own weights are frozen, the adapters, the
  multi-modal projection and the joint token encoder (trained from scratch, as without LoRA) train. A
  checkpoint holds only those; `checkpoint.load` rebuilds the rest from the base model (state.json's lm_path).
- `--fsdp`: every LM layer, the joint token encoder and the whole model are fully_shard units; the model's
  `logits` and `generate` are FSDP forward methods, so reward-guided tuning gathers the weights it uses.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from promptdrive.common.errors import BadValue, MissingDependency
from torch import nn

from .presets import LoRAConfig

GB = 1e9  # the estimate's unit (decimal gigabytes, as GPU memory is sold)


def autocast(device: torch.device, precision: str):
    """The context a forward pass runs in: bf16 autocast, or none for fp32."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# --- LoRA ------------------------------------------------------------------------------------------------------------
def _peft():
    try:
        import peft
    except ImportError:
        raise MissingDependency("--lora.rank needs peft: pip install 'promptdrive[scale]'") from None
    return peft


def has_lora(model: nn.Module) -> bool:
    """Whether a MultiModalLM's HF LM carries peft adapters."""
    return hasattr(getattr(getattr(model, "lm", None), "model", None), "peft_config")


def _matrices(model: nn.Module) -> dict[str, tuple[int, int]]:
    """(in, out) features of every linear layer of a HF model but its output layer: what all-linear adapts."""
    head = model.get_output_embeddings()
    out = {}
    for name, module in model.named_modules():
        if module is head:
            continue
        if isinstance(module, nn.Linear):
            out[name] = (module.in_features, module.out_features)
        elif type(module).__name__ == "Conv1D":  # GPT-2's linear layers: weight (in, out)
            out[name] = tuple(module.weight.shape)
    return out


def lora_targets(hf_model: nn.Module, targets: str) -> list[str]:
    """The full names of the modules `--lora.targets` selects: auto (peft's default for the architecture, else
    all-linear), all-linear (every linear layer but the output layer), or leaf names separated by commas."""
    matrices = _matrices(hf_model)
    if targets == "auto":
        from peft.utils.constants import TRANSFORMERS_MODELS_TO_LORA_TARGET_MODULES_MAPPING as DEFAULTS

        leaves = DEFAULTS.get(getattr(hf_model.config, "model_type", None))
        targets = ",".join(leaves) if leaves else "all-linear"
    if targets == "all-linear":
        return sorted(matrices)
    wanted = {t.strip() for t in targets.split(",") if t.strip()}
    chosen = sorted(n for n in matrices if n.rsplit(".", 1)[-1] in wanted)
    found = {n.rsplit(".", 1)[-1] for n in chosen}
    if wanted - found:
        have = sorted({n.rsplit(".", 1)[-1] for n in matrices})
        raise BadValue(f"--lora.targets {targets}: the LM has no linear layer named {', '.join(sorted(wanted - found))}"
                       f" (its linear layers: {', '.join(have)}; or auto, all-linear)")
    return chosen


def lora_parameter_count(hf_model: nn.Module, rank: int, targets: list[str]) -> int:
    """Parameters of rank-`rank` adapters on `targets` (works on a meta-device model): r·(in + out) each."""
    matrices = _matrices(hf_model)
    return sum(rank * sum(matrices[name]) for name in targets)


def apply_lora(model: nn.Module, cfg: LoRAConfig, targets: list[str] | None = None) -> dict:
    """Puts adapters on a MultiModalLM's HF LM (in place; `targets` as lora_targets returns them, default from
    cfg.targets) and freezes the LM's own weights; returns what state.json records of them."""
    peft = _peft()
    hf = model.lm.model
    targets = targets if targets is not None else lora_targets(hf, cfg.targets)
    config = peft.LoraConfig(r=cfg.rank, lora_alpha=cfg.alpha, lora_dropout=cfg.dropout, target_modules=targets,
                             bias="none", task_type="CAUSAL_LM")
    model.lm.model = peft.get_peft_model(hf, config)  # every weight of the LM frozen but the adapters'
    for p in model.lm.model.parameters():
        if p.requires_grad:
            p.data = p.data.float()  # adapters on a bf16 LM still train in fp32
    return {"rank": cfg.rank, "alpha": cfg.alpha, "dropout": cfg.dropout, "targets": targets}


def merge_lora(model: nn.Module) -> None:
    """Folds the adapters into the LM's weights (inference): the model is a plain MultiModalLM again."""
    model.lm.model = model.lm.model.merge_and_unload()


def frozen_names(model: nn.Module) -> set[str]:
    """State-dict names of the base LM's parameters that do not train (tied names included): what a LoRA
    checkpoint leaves to the base model. A frozen joint token encoder (--freeze-encoder) is not among them: no
    base model holds it, so the checkpoint keeps it."""
    return {n for n, p in model.named_parameters(remove_duplicate=False) if not p.requires_grad
            and n.startswith("lm.")}


# --- FSDP ------------------------------------------------------------------------------------------------------------
def transformer_layers(model: nn.Module) -> list[nn.Module]:
    """The LM's layers, each a unit of its own under FSDP: a HF model's `_no_split_modules`, the small LM's
    blocks; none for the driver."""
    lm = getattr(model, "lm", None)
    if lm is None:
        return []
    if hasattr(lm, "blocks"):
        return list(lm.blocks)
    hf = lm.model.get_base_model() if has_lora(model) else lm.model
    names = set(getattr(hf, "_no_split_modules", None) or [])
    return [m for m in hf.modules() if type(m).__name__ in names]


def shard(model: nn.Module) -> nn.Module:
    """FSDP2 in place: each LM layer, the joint token encoder and the whole model are fully_shard units (the
    process group must be up). The model's `logits` and `generate` gather its weights as its forward does."""
    from torch.distributed.fsdp import fully_shard, register_fsdp_forward_method

    for layer in transformer_layers(model):
        fully_shard(layer)
    fully_shard(model.encoder)
    fully_shard(model)
    for name in ("logits", "generate"):
        if hasattr(model, name):
            register_fsdp_forward_method(model, name)
    return model


def _options():
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    # The whole tensors, on the CPU, on rank 0 only (the others get empty dicts).
    return StateDictOptions(full_state_dict=True, cpu_offload=True)


def trainable_names(model: nn.Module) -> list[str]:
    """Names of the trained parameters, in the order the optimizer holds them."""
    return [n for n, p in model.named_parameters() if p.requires_grad]


def gather_state(model: nn.Module, optimizer: torch.optim.Optimizer) -> tuple[dict, dict]:
    """(the model's state dict, the optimizer's as `optimizer.state_dict()` lays it out: parameters by index) of a
    sharded model, whole on rank 0; every rank must call it."""
    from torch.distributed.checkpoint.state_dict import get_model_state_dict, get_optimizer_state_dict

    tensors = get_model_state_dict(model, options=_options())
    opt = get_optimizer_state_dict(model, optimizer, options=_options())
    index = {name: i for i, name in enumerate(trainable_names(model))}
    state = {index[name]: s for name, s in opt.get("state", {}).items()}
    groups = [dict(g, params=[index[name] for name in g["params"]]) for g in opt.get("param_groups", [])]
    return tensors, {"state": state, "param_groups": groups}


def load_sharded_optimizer(model: nn.Module, optimizer: torch.optim.Optimizer, state: dict) -> None:
    """Restores a sharded model's optimizer from a whole state laid out as `optimizer.state_dict()`'s."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

    names = trainable_names(model)
    whole = {"state": {names[i]: s for i, s in state["state"].items()},
             "param_groups": [dict(g, params=[names[i] for i in g["params"]]) for g in state["param_groups"]]}
    set_optimizer_state_dict(model, optimizer, whole, options=StateDictOptions(full_state_dict=True))


# --- the memory estimate ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LMShape:
    """What the activations of a decoder LM scale with."""

    hidden: int
    layers: int
    vocab: int

    @classmethod
    def of(cls, lm: nn.Module) -> LMShape:
        """Of a TinyCausalLM or an HFCausalLM."""
        if hasattr(lm, "cfg"):
            return cls(lm.cfg.width, lm.cfg.layers, lm.tokens.num_embeddings)
        c = lm.model.config
        return cls(c.hidden_size, c.num_hidden_layers, lm.model.get_input_embeddings().num_embeddings)


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes per GPU (rank): the model's weights, the gradients, AdamW's states and the activations of one batch."""

    weights: float
    gradients: float
    optimizer: float
    activations: float

    @property
    def total(self) -> float:
        return self.weights + self.gradients + self.optimizer + self.activations

    def parts(self) -> str:
        return (f"weights {_size(self.weights)}, gradients {_size(self.gradients)}, optimizer states "
                f"{_size(self.optimizer)}, activations ~{_size(self.activations)}")


def _size(n: float) -> str:
    return f"{n / GB:.1f} GB" if n >= 0.1 * GB else f"{n / 1e6:.1f} MB"


def estimate_memory(frozen: int, trained: int, shape: LMShape, batch: int, seq_len: int, precision: str = "fp32",
                    shards: int = 1, checkpointing: bool = False) -> MemoryEstimate:
    """A rough estimate of one rank's memory when training `trained` parameters (fp32, with fp32 gradients and
    AdamW's two fp32 moments) beside `frozen` ones (LoRA: bf16 under --train.precision bf16, else fp32), on batches
    of `batch` sequences of `seq_len` tokens. bf16 autocast keeps a bf16 copy of the trained weights during the
    forward pass. FSDP (`shards` ranks) divides the weights, gradients and optimizer states, not the activations.
    Activations: 34·h bytes per token and layer in 16-bit, twice that in fp32 (Korthikanti et al. 2022 without
    recomputation, its 5·heads·seq² attention scores left out: transformers' default attention, SDPA, runs a fused
    kernel on a GPU); with gradient checkpointing each layer keeps its input (h values a token) and one layer is
    recomputed at a time; plus the logits (16-bit or fp32, their fp32 copy for the loss and its gradient). The
    joint token encoder's activations are not in it (pd-train's probe measures a whole batch on the machine)."""
    act = 2 if precision == "bf16" else 4
    frozen_bytes = frozen * (2 if precision == "bf16" else 4)
    trained_bytes = trained * (4 + (2 if precision == "bf16" else 0))
    tokens = batch * seq_len
    layer = tokens * 34 * shape.hidden * act / 2
    if checkpointing:
        activations = shape.layers * tokens * shape.hidden * act + layer
    else:
        activations = shape.layers * layer
    activations += tokens * shape.vocab * (act + 4 + 4)
    return MemoryEstimate((frozen_bytes + trained_bytes) / shards, trained * 4 / shards, trained * 8 / shards,
                          activations)


def parameter_counts(model: nn.Module) -> tuple[int, int]:
    """(frozen, trained) parameters of a model (tied parameters once)."""
    frozen = trained = 0
    for p in model.parameters():
        if p.requires_grad:
            trained += p.numel()
        else:
            frozen += p.numel()
    return frozen, trained


def estimate_for_config(config, encoder, lora: LoRAConfig, batch: int, seq_len: int, precision: str = "bf16",
                        shards: int = 1, checkpointing: bool = False) -> tuple[MemoryEstimate, int, int]:
    """The estimate for a HF config (e.g. a Vicuna's LlamaConfig; nothing downloaded: the model is built on the meta
    device) with a joint token encoder of EncoderConfig `encoder` and its projection; returns it with the frozen and
    trained parameter counts."""
    from transformers import AutoModelForCausalLM

    from .encoder import JointTokenEncoder

    with torch.device("meta"):
        hf = AutoModelForCausalLM.from_config(config)
        multimodal = sum(p.numel() for p in JointTokenEncoder(encoder).parameters())
    h = config.hidden_size
    multimodal += encoder.token_dim * h + h + h * h + h  # the projection: Linear(token_dim, h), GELU, Linear(h, h)
    lm = sum(p.numel() for p in hf.parameters())
    if lora.rank:
        frozen, trained = lm, lora_parameter_count(hf, lora.rank, lora_targets(hf, lora.targets)) + multimodal
    else:
        frozen, trained = 0, lm + multimodal
    shape = LMShape(h, config.num_hidden_layers, config.vocab_size)
    return estimate_memory(frozen, trained, shape, batch, seq_len, precision, shards, checkpointing), frozen, trained


def describe_estimate(estimate: MemoryEstimate, frozen: int, trained: int, precision: str, lora_rank: int,
                      shards: int, batch: int, seq_len: int, checkpointing: bool) -> str:
    """"estimated 14.2 GB per GPU for a 6.76B-parameter model in bf16 with LoRA rank 16 (...): weights ..."."""
    total = frozen + trained
    how = [precision, f"LoRA rank {lora_rank} ({trained / 1e6:.1f}M trained)" if lora_rank else "all trained"]
    if shards > 1:
        how.append(f"FSDP over {shards} ranks")
    if checkpointing:
        how.append("gradient checkpointing")
    size = f"{total / 1e9:.2f}B" if total >= 1e9 else f"{total / 1e6:.1f}M"
    return (f"estimated {_size(estimate.total)} per GPU for a {size}-parameter model ({', '.join(how)}; batch "
            f"{batch} × {seq_len} tokens): {estimate.parts()}")
