"""Checkpoints: safetensors for every tensor (weights, optimizer moments, RNG state) and JSON for the rest; no pickle,
and loading refuses anything else.

    <out>/step-000200/model.safetensors       the model (shared tensors handled by safetensors); of a LoRA run only
                                              what trained: adapters, projection, encoder (state.json's `lora`)
                      optimizer.safetensors   AdamW moments, as "<param index>.<name>", and the RNG states
                      state.json              kind, step, preset, data, optimizer groups, format
    <out>/latest                              the newest step folder's name
    <out>/tokenizer.json                      (lm) the BPE tokenizer
"""

from __future__ import annotations

import errno
import json
import shutil
from dataclasses import asdict
from pathlib import Path

import torch
from promptdrive.common.outputs import temporary_name, write_atomic
from promptdrive.common.errors import PromptDriveError
from promptdrive.common.outputs import process_running
from promptdrive.common.hashing import sha256_of
from safetensors import SafetensorError
from safetensors.torch import load_file, load_model, save_file, save_model

from . import scale
from .presets import SECTIONS

CHECKPOINT_VERSION = 1
WEIGHT_FILES = ("model.safetensors", "optimizer.safetensors")  # hashed into state.json, checked on load
KEEP = 3  # newest checkpoints kept


class CheckpointProblem(PromptDriveError):
    """A checkpoint that does not fit: names the file and the difference."""


def checkpoint_dir(out: Path) -> Path:
    return Path(out)


def latest(out: Path) -> Path | None:
    pointer = checkpoint_dir(out) / "latest"
    if not pointer.is_file():
        return None
    path = checkpoint_dir(out) / pointer.read_text().strip()
    if not (path / "state.json").is_file():
        raise CheckpointProblem(f"{pointer}: points at {path.name}, which holds no state.json")
    return path


def trained_tensors(model: torch.nn.Module, tensors: dict | None = None) -> dict | None:
    """What a checkpoint keeps of a LoRA model: its state dict (or `tensors`, gathered from FSDP ranks) but the
    frozen LM weights, which the base model holds; None for a model that trains whole."""
    if not scale.has_lora(model):
        return None
    frozen = scale.frozen_names(model)
    return {k: v for k, v in (model.state_dict() if tensors is None else tensors).items() if k not in frozen}


def _unshared(tensors: dict) -> dict:
    """Contiguous tensors, a copy of each one that shares memory with another (safetensors' save_file refuses)."""
    out, seen = {}, set()
    for k, v in tensors.items():
        v = v.detach().contiguous()
        if v.data_ptr() in seen:
            v = v.clone()
        seen.add(v.data_ptr())
        out[k] = v
    return out


def save(out: Path, step: int, model: torch.nn.Module, optimizer: torch.optim.Optimizer, state: dict,
         generator: torch.Generator, gathered: tuple[dict, dict] | None = None) -> Path:
    """Writes step-<step>/ under a temporary name, renames it, then moves the `latest` pointer. `gathered`: the
    model's and the optimizer's whole state dicts of a sharded (FSDP) model (scale.gather_state)."""
    root = checkpoint_dir(out)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step-{step:06d}"
    tmp = temporary_name(final)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        tensors = trained_tensors(model, gathered[0] if gathered else None)
        if tensors is None and gathered is None:
            save_model(model, str(tmp / "model.safetensors"))
        else:
            save_file(_unshared(gathered[0] if tensors is None else tensors), str(tmp / "model.safetensors"))
        opt = gathered[1] if gathered else optimizer.state_dict()
        tensors = {f"{i}.{k}": v.contiguous() for i, s in opt["state"].items() for k, v in s.items()
                   if isinstance(v, torch.Tensor)}
        tensors["rng.torch"] = torch.get_rng_state()
        tensors["rng.generator"] = generator.get_state()
        save_file(tensors, str(tmp / "optimizer.safetensors"))
        files = {name: sha256_of(tmp / name) for name in WEIGHT_FILES}
        meta = dict(state, step=step, checkpoint_version=CHECKPOINT_VERSION, optimizer_groups=opt["param_groups"],
                    files=files)
        (tmp / "state.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)  # nothing half written is left behind
        if not isinstance(e, OSError) and "No space left on device" in str(e):  # safetensors' own error type
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp)) from None
        raise
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    pointer = root / "latest"
    write_atomic(pointer, final.name + "\n")
    for old in sorted(root.glob("step-*"))[:-KEEP]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def remove_litter(out: Path) -> list[str]:
    """Remove the temporary files and folders (`.<name>.tmp-<pid>`) that a killed run left in `out`, those of
    processes that no longer run; returns their names."""
    removed = []
    for path in sorted(Path(out).glob(".*.tmp-*")):
        pid = path.name.rsplit(".tmp-", 1)[1].split(".")[0]
        if pid.isdigit() and process_running(int(pid)):
            continue
        shutil.rmtree(path) if path.is_dir() else path.unlink()
        removed.append(path.name)
    return removed


def read_state(path: Path) -> dict:
    try:
        state = json.loads((path / "state.json").read_text())
    except (OSError, ValueError) as e:
        raise CheckpointProblem(f"{path / 'state.json'}: unreadable ({e})") from None
    if state.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise CheckpointProblem(f"{path / 'state.json'}: checkpoint format {state.get('checkpoint_version')}, "
                                f"this PromptDrive reads {CHECKPOINT_VERSION}")
    return state


def check_compatible(path: Path, state: dict, expected: dict) -> None:
    """The checkpoint's kind and model sizes must be the run's (training settings may change)."""
    expected = json.loads(json.dumps(expected))  # tuples as JSON lists, as the checkpoint holds them
    for key in ("kind", "lm_path"):
        if state.get(key) != expected.get(key):
            raise CheckpointProblem(f"{path}: a checkpoint of {key}={state.get(key)!r}, this run is "
                                    f"{key}={expected.get(key)!r}; use another --out or the same settings")
    for section in ("encoder", "lm", "lora"):
        # A checkpoint from before a section existed had its defaults.
        default = asdict(SECTIONS[section]())
        # Fields added later have their defaults in an older checkpoint.
        have = {**default, **state["preset"].get(section, {})}
        want = {**default, **expected["preset"].get(section, {})}
        diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
        if diff and (section == "encoder" or state["kind"] == "lm"):
            raise CheckpointProblem(f"{path}: model sizes differ from this run's in {section}: "
                                    + ", ".join(f"{k} ({have.get(k)} there, {want.get(k)} here)" for k in diff))


def load(path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None,
         generator: torch.Generator | None) -> dict:
    """Restores model (strictly), optimizer and RNG from a step folder; returns its state.json. A LoRA checkpoint
    (state.json's `lora`) restores what trained into a model built from its base LM: one that carries adapters
    already (a resumed run) gets them loaded, a plain one (pd-eval's agents) gets them put on, loaded and merged
    into its weights. `optimizer` None: the optimizer's file is still read for the RNG states."""
    others = sorted(p.name for p in path.iterdir() if p.suffix in (".pt", ".pth", ".bin", ".pkl", ".ckpt"))
    if others:
        raise CheckpointProblem(f"{path}: holds {others}; PromptDrive loads safetensors only (no pickle)")
    state = read_state(path)
    _verify_files(path, state)
    try:
        if state.get("lora"):
            missing, unexpected = _load_lora(path, model, state)
        else:
            missing, unexpected = load_model(model, str(path / "model.safetensors"), strict=False)
    except SafetensorError as e:
        raise CheckpointProblem(f"{path / 'model.safetensors'}: not a readable safetensors file ({e})") from None
    except RuntimeError as e:
        raise CheckpointProblem(f"{path / 'model.safetensors'}: does not fit the model: {str(e)[:300]}") from None
    if missing or unexpected:
        raise CheckpointProblem(f"{path / 'model.safetensors'}: does not fit the model "
                                f"(missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]})")
    try:
        tensors = load_file(str(path / "optimizer.safetensors"))
    except SafetensorError as e:
        raise CheckpointProblem(f"{path / 'optimizer.safetensors'}: not a readable safetensors file ({e})") from None
    if optimizer is not None:
        optimizer.load_state_dict(optimizer_state(tensors, state))
    torch.set_rng_state(tensors["rng.torch"])
    if generator is not None:
        generator.set_state(tensors["rng.generator"])
    return state


def _verify_files(path: Path, state: dict) -> None:
    files = state.get("files")
    unhashed = [n for n in WEIGHT_FILES if not isinstance(files, dict) or not isinstance(files.get(n), str)]
    if unhashed:  # weights that cannot be verified are not loaded: a flipped bit in a tensor still loads
        raise CheckpointProblem(f"{path / 'state.json'}: records no sha256 of {', '.join(unhashed)} (an edited "
                                "state.json: pd-train writes one for every weight file), so its weights cannot be "
                                "verified; resume from an older step-* or start a new --out")
    for name, digest in files.items():
        if not (path / name).is_file():
            raise CheckpointProblem(f"{path / name}: missing (state.json lists it)")
        if sha256_of(path / name) != digest:
            raise CheckpointProblem(f"{path / name}: sha256 differs from the one in state.json (damaged or "
                                    "replaced); resume from an older step-* or start a new --out")


def verified_weights(path: Path, state: dict) -> dict:
    """The model tensors of a step folder (its model.safetensors), once its files match state.json's hashes."""
    _verify_files(path, state)
    try:
        return load_file(str(path / "model.safetensors"))
    except SafetensorError as e:
        raise CheckpointProblem(f"{path / 'model.safetensors'}: not a readable safetensors file ({e})") from None


def optimizer_state(tensors: dict, state: dict) -> dict:
    """The optimizer's state dict (`optimizer.state_dict()`'s layout) from optimizer.safetensors and state.json."""
    opt_state: dict = {}
    for key, value in tensors.items():
        if key.startswith("rng."):
            continue
        index, name = key.split(".", 1)
        opt_state.setdefault(int(index), {})[name] = value
    return {"state": opt_state, "param_groups": state["optimizer_groups"]}


def read_optimizer(path: Path) -> dict:
    """A step folder's optimizer state (for a sharded model: scale.load_sharded_optimizer)."""
    return optimizer_state(load_file(str(path / "optimizer.safetensors")), read_state(path))


def _load_lora(path: Path, model: torch.nn.Module, state: dict) -> tuple[list, list]:
    """Loads a LoRA checkpoint's tensors (see load); returns the missing and unexpected names, the frozen base
    weights not counted missing."""
    from .presets import Preset

    tensors = load_file(str(path / "model.safetensors"))
    merge = not scale.has_lora(model)
    if merge:
        if not hasattr(getattr(model, "lm", None), "model"):
            raise CheckpointProblem(f"{path}: a LoRA checkpoint of the Hugging Face LM {state.get('lm_path')}; "
                                    "load it into a model built from that LM")
        scale.apply_lora(model, Preset.from_dict(state["preset"]).lora, state["lora"]["targets"])
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    frozen = scale.frozen_names(model)
    if merge:
        scale.merge_lora(model)
    return [k for k in missing if k not in frozen], list(unexpected)
