"""The trainer at the paper's LM sizes, on the CPU with a tiny Hugging Face Llama built here: LoRA (only the
adapters, the projection and the encoder train; checkpoints hold only them and load for inference), bf16 autocast,
gradient checkpointing, FSDP on one gloo rank, the memory estimate (a 7B Llama config on the meta device); PPO
with several update passes whose clip binds; the driver on task-1 rows only; the uncertainty head's training and
its precision and recall."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

torch = pytest.importorskip("torch", reason="the trainer needs torch: pip install 'promptdrive[train]'")
transformers = pytest.importorskip("transformers")
peft = pytest.importorskip("peft", reason="LoRA needs peft: pip install 'promptdrive[scale]'")

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.datasets.format import INFO_FILE, CorpusInfo, ShardWriter, open_corpus, verify_shards
from promptdrive.descriptor.codec import NumberCodec
from promptdrive.descriptor.describe import describe_run
from promptdrive.trainer import checkpoint, loop, rl, scale
from promptdrive.trainer.data import DRIVER_COLUMNS, LM_COLUMNS, CorpusStream, make_loader, task_rows
from promptdrive.trainer.lm import HFCausalLM, MultiModalLM, TinyCausalLM, load_hf_tokenizer, train_tokenizer
from promptdrive.trainer.loop import read_metrics, uncertainty_scores
from promptdrive.trainer.pd_train import main
from promptdrive.trainer.presets import PRESETS, LoRAConfig
from safetensors import safe_open


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("scale")
    collect(CollectConfig(routes=3, towns=["grid-small-v1"], route_length=100.0, seed=5), root / "run", 2, quiet=True)
    describe_run(root / "run", root / "corpus", quiet=True)
    return root / "corpus"


def train_rows(corpus: Path) -> list[dict]:
    src = open_corpus(corpus)
    return [r for s in src.shards if s["split"] == "train" for r in pq.read_table(corpus / s["path"]).to_pylist()]


def write_corpus(corpus: Path, out: Path, splits: dict[str, list[dict]], row_group_rows: int = 256) -> Path:
    """A corpus of these rows per split, written by the corpus's own writer (so info.json's sizes and sha256 are
    the shards'), with the source's geometry."""
    src = open_corpus(corpus)
    shards, tasks = [], {}
    for split, rows in splits.items():
        writer = ShardWriter(out, split, row_group_rows=row_group_rows)
        for row in rows:
            writer.add(dict(row, split=split))
            tasks[str(row["task"])] = tasks.get(str(row["task"]), 0) + 1
        shards += writer.close()
    info = CorpusInfo(counts={s: len(r) for s, r in splits.items()}, task_counts=tasks, source_run=src.source_run,
                      shards=shards, sensors=src.sensors, bev_grid=src.bev_grid, commands=src.commands)
    (out / INFO_FILE).write_text(info.to_json())
    assert verify_shards(out, open_corpus(out)) > 0
    return out


@pytest.fixture(scope="module")
def small(corpus, tmp_path_factory):
    return write_corpus(corpus, tmp_path_factory.mktemp("small"), {"train": train_rows(corpus)[:4]})


@pytest.fixture(scope="module")
def llama(small, tmp_path_factory):
    """A tiny Llama (2 layers, width 32) with a BPE tokenizer of the corpus text, saved as safetensors."""
    batch = next(iter(CorpusStream(small, "train", LM_COLUMNS, 4, infinite=False, workers=0)))
    tok = train_tokenizer(batch["target"] + batch["prompt"] + batch["system"], 300)
    hf_tok = transformers.PreTrainedTokenizerFast(tokenizer_object=tok.tok, eos_token="<eos>", pad_token="<pad>",
                                                  bos_token="<bos>", additional_special_tokens=["<mm_tokens>"])
    config = transformers.LlamaConfig(vocab_size=len(hf_tok), hidden_size=32, intermediate_size=64,
                                      num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
                                      max_position_embeddings=1024)
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("llama") / "tiny-llama"
    transformers.LlamaForCausalLM(config).save_pretrained(path)
    hf_tok.save_pretrained(path)
    assert (path / "model.safetensors").is_file()
    return path


def lm_args(data: Path, out: Path, llama: Path, *extra: str) -> list[str]:
    return ["lm", "--data", str(data), "--out", str(out), "--lm", str(llama), "--batch-size", "2", "--quiet",
            "--workers", "0", "--train.log_every", "1", *extra]


def keep_built(monkeypatch) -> dict:
    """pd-train's model, kept with a copy of its starting weights."""
    built = {}
    build = loop.build_model

    def keep(spec, tokenizer):
        model, lora = build(spec, tokenizer)
        built.update(model=model, before={n: p.detach().clone() for n, p in model.named_parameters()})
        return model, lora

    monkeypatch.setattr(loop, "build_model", keep)
    return built


def plain_lm(llama: Path) -> MultiModalLM:
    """The model pd-eval's lm agent builds before it loads a checkpoint (evaluator/lm_agent.py)."""
    tok = load_hf_tokenizer(llama)
    return MultiModalLM(PRESETS["tiny"].encoder, HFCausalLM(llama, tok), tok)


# --- LoRA ------------------------------------------------------------------------------------------------------------
def test_lora_trains_only_the_adapters_the_projection_and_the_encoder(small, llama, tmp_path, monkeypatch, capsys):
    built = keep_built(monkeypatch)
    out = tmp_path / "ck"
    args = lm_args(small, out, llama, "--steps", "3", "--lora.rank", "4", "--lr", "1e-2")
    args.remove("--quiet")  # the memory estimate is printed
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "pd-train: estimated " in err and ("GB per GPU" in err or "MB per GPU" in err)
    assert "LoRA rank 4" in err and "weights " in err and "optimizer states" in err and "activations ~" in err
    model, before = built["model"], built["before"]
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}
    assert all("lora_" in n or n.startswith(("project.", "encoder.")) for n in trained)
    assert any("lora_A" in n for n in trained) and any("lora_B" in n for n in trained)
    assert any(n.startswith("project.") for n in trained) and any(n.startswith("encoder.") for n in trained)
    assert all(n.startswith("lm.") and "lora_" not in n for n in frozen)
    assert sum(before[n].numel() for n in frozen) > 10_000  # the whole Llama
    params = dict(model.named_parameters())
    for name in frozen:
        assert torch.equal(params[name].detach(), before[name]), f"{name} changed"
    for name in trained:
        assert not torch.equal(params[name].detach(), before[name]), f"{name} did not train"


def test_a_lora_checkpoint_holds_only_what_trained_and_loads_for_inference(small, llama, tmp_path, monkeypatch):
    built = keep_built(monkeypatch)
    out = tmp_path / "ck"
    assert main(lm_args(small, out, llama, "--steps", "2", "--lora.rank", "4", "--lora.targets", "all-linear",
                        "--lr", "1e-2")) == 0
    step = checkpoint.latest(out)
    assert sorted(p.name for p in step.iterdir()) == ["model.safetensors", "optimizer.safetensors", "state.json"]
    model = built["model"]
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    buffers = {n for n in model.state_dict() if n not in dict(model.named_parameters(remove_duplicate=False))}
    with safe_open(str(step / "model.safetensors"), "pt") as f:
        saved = set(f.keys())
    assert saved == trained | buffers  # the adapters, the projection, the encoder and its batch-norm statistics
    assert buffers and all(n.startswith("encoder.") for n in buffers)
    assert not any("base_layer" in n or "embed_tokens" in n or "lm_head" in n for n in saved)
    state = json.loads((step / "state.json").read_text())
    assert state["lm_path"] == str(llama) and state["lora"]["rank"] == 4
    # all-linear: every linear layer of both blocks, not the output layer.
    assert len(state["lora"]["targets"]) == 2 * 7 and not any("lm_head" in t for t in state["lora"]["targets"])
    # pd-eval's way: a plain model of the base LM, then checkpoint.load; the adapters come merged in.
    plain = plain_lm(llama)
    checkpoint.load(step, plain, None, None)
    assert not scale.has_lora(plain) and not any("lora_" in n for n in plain.state_dict())
    batch = next(iter(CorpusStream(small, "train", LM_COLUMNS, 2, infinite=False, workers=0)))
    model.eval(), plain.eval()
    with torch.no_grad():
        trained_loss, plain_loss = float(model(batch)[0]), float(plain(batch)[0])
        ids = [model.context_ids(batch["system"][0], batch["prompt"][0])]
        joint = model.encoder(batch)[:1]
        assert plain.generate(ids, joint, 8) == model.generate(ids, joint, 8)
    assert plain_loss == pytest.approx(trained_loss, rel=1e-5)


def test_a_lora_run_resumes_at_the_same_step_and_loss(small, llama, tmp_path):
    common = ("--lora.rank", "4", "--lora.dropout", "0.1", "--train.checkpoint_every", "2", "--lr", "1e-2")
    assert main(lm_args(small, tmp_path / "a", llama, "--steps", "4", *common)) == 0
    assert main(lm_args(small, tmp_path / "b", llama, "--steps", "2", *common)) == 0
    assert main(lm_args(small, tmp_path / "b", llama, "--steps", "4", *common)) == 0
    a = {r["step"]: r["loss"] for r in read_metrics(tmp_path / "a" / "metrics.jsonl")}
    b = {r["step"]: r["loss"] for r in read_metrics(tmp_path / "b" / "metrics.jsonl")}
    assert sorted(b) == [1, 2, 3, 4] and checkpoint.read_state(checkpoint.latest(tmp_path / "b"))["step"] == 4
    for step in (3, 4):
        assert b[step] == pytest.approx(a[step], rel=1e-5), step
    assert a[4] != a[3]


def test_lora_settings_are_checked_naming_the_flag(small, llama, tmp_path, capsys):
    cases = [(["--lora.rank", "4"], "--lora.rank 4: LoRA adapts a Hugging Face LM; give pd-train lm --lm PATH"),
             (["--lm", str(llama), "--lora.rank", "4", "--lora.targets", "q_proj,nope"],
              "--lora.targets q_proj,nope: the LM has no linear layer named nope (its linear layers: down_proj,"),
             (["--lm", str(llama), "--lora.rank", "-1"], "--lora.rank -1: must be at least 0"),
             (["--train.precision", "fp16"], "--train.precision fp16: expected fp32 or bf16")]
    for extra, needle in cases:
        capsys.readouterr()
        assert main(["lm", "--data", str(small), "--out", str(tmp_path / "ck"), "--quiet", "--workers", "0",
                     "--steps", "1", *extra]) == 2, extra
        assert needle in capsys.readouterr().err, needle


# --- bf16, gradient checkpointing ------------------------------------------------------------------------------------
def test_bf16_autocast_trains_a_few_steps_with_finite_losses(small, llama, tmp_path, monkeypatch):
    built = keep_built(monkeypatch)
    assert main(lm_args(small, tmp_path / "lm", llama, "--steps", "3", "--lora.rank", "4", "--train.precision",
                        "bf16")) == 0
    rows = read_metrics(tmp_path / "lm" / "metrics.jsonl")
    assert len(rows) == 3 and all(math.isfinite(r["mle"]) for r in rows)
    model = built["model"]
    # The frozen LM is held in bf16; what trains stays fp32.
    assert {p.dtype for p in model.parameters() if not p.requires_grad} == {torch.bfloat16}
    assert {p.dtype for p in model.parameters() if p.requires_grad} == {torch.float32}
    assert main(["driver", "--data", str(small), "--out", str(tmp_path / "driver"), "--steps", "3", "--batch-size",
                 "2", "--quiet", "--workers", "0", "--train.log_every", "1", "--train.precision", "bf16"]) == 0
    rows = read_metrics(tmp_path / "driver" / "metrics.jsonl")
    assert len(rows) == 3 and all(math.isfinite(r["loss"]) and math.isfinite(r["waypoint_l1"]) for r in rows)


def _loss_and_grads(model, batch) -> tuple[float, dict]:
    model.zero_grad(set_to_none=True)
    loss, _ = model(batch)
    loss.backward()
    return float(loss), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("which", ["tiny", "hf"])
def test_gradient_checkpointing_gives_the_same_loss_and_gradients(small, llama, which):
    batch = next(iter(CorpusStream(small, "train", LM_COLUMNS, 2, infinite=False, workers=0)))
    results = []
    for checkpointing in (False, True):
        torch.manual_seed(0)
        if which == "tiny":
            tok = train_tokenizer(batch["target"] + batch["prompt"] + batch["system"], 300)
            lm = TinyCausalLM(PRESETS["tiny"].lm, len(tok))
        else:
            tok = load_hf_tokenizer(llama)
            lm = HFCausalLM(llama, tok)
        if checkpointing:
            lm.enable_gradient_checkpointing()
        model = MultiModalLM(PRESETS["tiny"].encoder, lm, tok).train()
        results.append(_loss_and_grads(model, batch))
    (plain_loss, plain), (ck_loss, ck) = results
    assert ck_loss == pytest.approx(plain_loss, rel=1e-6) and plain.keys() == ck.keys()
    for name in plain:
        assert torch.allclose(ck[name], plain[name], rtol=1e-4, atol=1e-7), name


# --- PPO with several update passes ----------------------------------------------------------------------------------
def target_rollouts(model, batch, aux, rows, rollouts, max_new_tokens, generator, codec=NumberCodec()):
    """Stand-in for rl.sample_rollouts: each row's own action as the sample (an untrained LM writes no numbers),
    its numbers' advantages +1 and -1 in turn."""
    out = []
    for i in range(min(rows, len(batch["target"]))):
        target = batch["target"][i]
        ctx = model.context_ids(batch["system"][i], batch["prompt"][i])
        ids, offsets = model.tokenizer.encode(target)
        numbers = codec.parameter_spans(target)
        owner = [next((k for k, (a, b) in enumerate(numbers) if s < b and e > a), None) for s, e in offsets]
        start = next(j for j, k in enumerate(owner) if k is not None)
        mask = torch.tensor([k is not None for k in owner[start:]])
        adv = torch.tensor([0.0 if k is None else (1.0 if k % 2 == 0 else -1.0) for k in owner[start:]])
        out.append(rl.Rollout(i, ctx + ids, len(ctx) + start, mask, adv, -1.0, -1.5))
    return out


def test_ppo_clip_binds_after_the_first_pass(small, monkeypatch):
    batch = next(iter(CorpusStream(small, "train", LM_COLUMNS, 2, infinite=False, workers=0)))
    tok = train_tokenizer(batch["target"] + batch["prompt"] + batch["system"], 300)
    torch.manual_seed(0)
    model = MultiModalLM(PRESETS["tiny"].encoder, TinyCausalLM(PRESETS["tiny"].lm, len(tok)), tok).train()
    samples = target_rollouts(model, batch, {}, 2, 1, 0, None)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    clip = 0.2
    seen = []
    original = rl.clipped_pg_loss

    def spy(logits, tokens, old, adv, mask, clip):
        logits.retain_grad()
        seen.append((logits, tokens, old, adv, mask))
        return original(logits, tokens, old, adv, mask, clip)

    monkeypatch.setattr(rl, "clipped_pg_loss", spy)
    bound_somewhere = False
    for k in range(4):  # update passes on the same samples
        seen.clear()
        optimizer.zero_grad()
        loss, stats = rl.rollout_loss(model, samples, model.encoder(batch), [0, 1], clip)
        loss.backward()
        binds_total = 0
        for logits, tokens, old, adv, mask in seen:
            logp = torch.log_softmax(logits.detach().float(), -1).gather(1, tokens[:, None])[:, 0]
            ratio = torch.exp(logp - old)
            grad = logits.grad.abs().sum(1)
            binds = rl.clip_binds(ratio, adv, clip) & mask
            if k == 0:  # the sampling policy itself: the ratio is 1, nothing is clipped
                assert torch.allclose(ratio, torch.ones_like(ratio)) and not binds.any()
            outside = ((ratio < 1 - clip) | (ratio > 1 + clip)) & mask
            bound_somewhere |= bool(outside.any())
            # Where the clipped term is the smaller one, the token gets no gradient; the others do.
            assert float(grad[binds].sum()) == 0.0 if binds.any() else True
            assert bool((grad[mask & ~binds] > 0).all()) and float(grad[~mask].sum()) == 0.0
            binds_total += int(binds.sum())
        assert stats["rl_clip_fraction"] == pytest.approx(binds_total / sum(int(s[4].sum()) for s in seen))
        if k > 0 and binds_total:
            break
        optimizer.step()
    assert bound_somewhere and binds_total > 0, "the clip never bound"


def test_pd_train_makes_rl_epochs_update_passes_per_sampled_batch(small, tmp_path, monkeypatch):
    monkeypatch.setattr(rl, "sample_rollouts", target_rollouts)
    calls = []
    original = rl.rollout_loss
    monkeypatch.setattr(rl, "rollout_loss", lambda *a, **k: calls.append(1) or original(*a, **k))
    out = tmp_path / "ck"
    assert main(["lm", "--data", str(small), "--out", str(out), "--steps", "2", "--batch-size", "2", "--quiet",
                 "--workers", "0", "--train.log_every", "1", "--rl-weight", "1", "--train.rl_samples", "2",
                 "--train.rl_epochs", "4", "--lr", "1e-2", "--train.warmup_steps", "0"]) == 0
    assert len(calls) == 2 * 4
    rows = read_metrics(out / "metrics.jsonl")
    assert all(0 <= r["rl_clip_fraction"] <= 1 for r in rows) and max(r["rl_clip_fraction"] for r in rows) > 0
    assert all(r["loss"] == pytest.approx(r["mle"] + r["rl"]) for r in rows)


# --- FSDP ------------------------------------------------------------------------------------------------------------
def test_fsdp_on_one_gloo_rank_trains_checkpoints_and_resumes_like_the_plain_run(small, llama, tmp_path,
                                                                                   monkeypatch):
    """torch's FSDP2 (fully_shard) on a process group of one (gloo, the CPU): the same losses as the unsharded
    run, PPO passes through the sharded model's generate/logits, a checkpoint that loads into a plain model."""
    monkeypatch.setattr(rl, "sample_rollouts", target_rollouts)
    common = ("--lora.rank", "4", "--lora.dropout", "0", "--train.checkpoint_every", "2", "--lr", "1e-2",
              "--rl-weight", "0.5", "--train.rl_samples", "1", "--train.rl_epochs", "2")
    assert main(lm_args(small, tmp_path / "plain", llama, "--steps", "4", *common)) == 0
    assert main(lm_args(small, tmp_path / "fsdp", llama, "--steps", "4", "--fsdp", *common)) == 0
    assert main(lm_args(small, tmp_path / "resumed", llama, "--steps", "2", "--fsdp", *common)) == 0
    assert main(lm_args(small, tmp_path / "resumed", llama, "--steps", "4", "--fsdp", *common)) == 0
    assert not torch.distributed.is_initialized()  # pd-train closed its group
    losses = {name: {r["step"]: r["loss"] for r in read_metrics(tmp_path / name / "metrics.jsonl")}
              for name in ("plain", "fsdp", "resumed")}
    assert sorted(losses["fsdp"]) == [1, 2, 3, 4]
    for step in (1, 2, 3, 4):
        assert losses["fsdp"][step] == pytest.approx(losses["plain"][step], rel=1e-4), step
        assert losses["resumed"][step] == pytest.approx(losses["fsdp"][step], rel=1e-5), step
    step = checkpoint.latest(tmp_path / "fsdp")
    with safe_open(str(step / "model.safetensors"), "pt") as f:
        assert not any("base_layer" in k for k in f.keys())
    checkpoint.load(step, plain_lm(llama), None, None)


# --- the memory estimate ---------------------------------------------------------------------------------------------
LLAMA_7B = dict(hidden_size=4096, intermediate_size=11008, num_hidden_layers=32, num_attention_heads=32,
                num_key_value_heads=32, vocab_size=32000)


def test_memory_estimate_of_a_7b_llama_config():
    config = transformers.LlamaConfig(**LLAMA_7B)
    with torch.device("meta"):
        hf = transformers.LlamaForCausalLM(config)
    params = sum(p.numel() for p in hf.parameters())
    assert params == 6_738_415_616  # Llama / Vicuna 7B
    targets = scale.lora_targets(hf, "auto")  # peft's default for llama: q_proj, v_proj
    assert len(targets) == 64 and scale.lora_parameter_count(hf, 16, targets) == 32 * 2 * 16 * (4096 + 4096)
    everything = scale.lora_targets(hf, "all-linear")
    assert len(everything) == 32 * 7 and scale.lora_parameter_count(hf, 16, everything) == 39_976_960
    encoder = PRESETS["paper"].encoder
    lora, frozen, trained = scale.estimate_for_config(config, encoder, LoRAConfig(rank=16), 8, 1024, "bf16")
    assert frozen == params and trained > 8_388_608  # the adapters, the projection and the encoder
    assert lora.weights == frozen * 2 + trained * 6  # bf16 base; fp32 trained weights and their bf16 copies
    assert lora.gradients == trained * 4 and lora.optimizer == trained * 8
    assert 13.4e9 < lora.weights < 14.0e9
    # 34·h bytes a token and layer in bf16, 8 × 1024 tokens, 32 layers; the logits: bf16, fp32 and its gradient.
    assert lora.activations == 8 * 1024 * (32 * 34 * 4096 + 32000 * 10)
    full, frozen, trained = scale.estimate_for_config(config, encoder, LoRAConfig(), 8, 1024, "fp32")
    assert frozen == 0 and full.weights + full.gradients + full.optimizer == trained * 16
    assert full.weights + full.gradients + full.optimizer > 80e9  # does not fit one 80 GB GPU
    sharded, _, _ = scale.estimate_for_config(config, encoder, LoRAConfig(), 8, 1024, "fp32", shards=8)
    assert sharded.optimizer == pytest.approx(full.optimizer / 8) and sharded.activations == full.activations
    checkpointed, _, _ = scale.estimate_for_config(config, encoder, LoRAConfig(rank=16), 8, 1024, "bf16",
                                                   checkpointing=True)
    assert checkpointed.activations == 8 * 1024 * (32 * 4096 * 2 + 34 * 4096 + 32000 * 10)
    line = scale.describe_estimate(lora, params, int(lora.gradients // 4), "bf16", 16, 1, 8, 1024, False)
    assert line.startswith(f"estimated {lora.total / 1e9:.1f} GB per GPU for a 6.79B-parameter model (bf16, LoRA "
                           f"rank 16 ({lora.gradients / 4e6:.1f}M trained); batch 8 × 1024 tokens): weights "
                           f"{lora.weights / 1e9:.1f} GB, gradients 0.2 GB, optimizer states 0.4 GB, activations ~")


def test_lora_parameter_count_is_what_peft_trains(llama):
    hf = transformers.AutoModelForCausalLM.from_pretrained(llama)
    with torch.device("meta"):
        meta = transformers.AutoModelForCausalLM.from_config(hf.config)
    for targets in ("auto", "all-linear", "gate_proj,o_proj"):
        names = scale.lora_targets(hf, targets)
        wrapped = peft.get_peft_model(transformers.AutoModelForCausalLM.from_pretrained(llama),
                                      peft.LoraConfig(r=8, target_modules=names))
        adapters = sum(p.numel() for p in wrapped.parameters() if p.requires_grad)
        assert scale.lora_parameter_count(meta, 8, scale.lora_targets(meta, targets)) == adapters, targets


# --- tasks and the uncertainty head ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tasks_corpus(corpus, tmp_path_factory):
    """40 frames with a row of each task (interleaved: mixed row groups of 32), then a row group of task 2 only."""
    rows = train_rows(corpus)
    mixed = [dict(r, task=t, prompt=r["prompt"] + f" (task {t})") for r in rows[:40] for t in (1, 2, 3)]
    only_two = [dict(r, task=2) for r in rows[40:72]]
    return write_corpus(corpus, tmp_path_factory.mktemp("tasks"), {"train": mixed + only_two}, row_group_rows=32)


def test_the_driver_streams_task_1_rows_and_the_lm_every_row(corpus, tasks_corpus, tmp_path):
    ids = [r["sample_id"] for r in train_rows(corpus)]
    driver = CorpusStream(tasks_corpus, "train", DRIVER_COLUMNS, 7, infinite=False, workers=0,
                          tasks=loop.stream_tasks("driver"))
    assert [i for b in driver for i in b["sample_id"]] == ids[:40]
    every = CorpusStream(tasks_corpus, "train", LM_COLUMNS, 7, infinite=False, workers=0,
                         tasks=loop.stream_tasks("lm"))
    assert every.rows() == 40 * 3 + 32
    prompts = [p for b in every for p in b["prompt"]]
    assert sum(p.endswith("(task 3)") for p in prompts) == 40
    out = tmp_path / "ck"
    assert main(["driver", "--data", str(tasks_corpus), "--out", str(out), "--steps", "1", "--quiet",
                 "--workers", "0"]) == 0
    assert checkpoint.read_state(checkpoint.latest(out))["tasks"] == [1]


def test_the_task_filter_reads_only_mixed_row_groups(tasks_corpus, monkeypatch):
    shard = next(iter(sorted((tasks_corpus / "data").glob("train-*.parquet"))))
    file = pq.ParquetFile(shard)
    last = file.metadata.num_row_groups - 1  # task 2 only
    assert task_rows(file, 0, (1, 2, 3)) is None and task_rows(file, 0, (1,)).tolist() == list(range(0, 32, 3))

    def no_read(*args, **kwargs):
        raise AssertionError("read a row group its statistics decide")

    monkeypatch.setattr(file, "read_row_group", no_read)
    assert task_rows(file, last, (2,)) is None and task_rows(file, last, (1,)).tolist() == []


def test_a_filtered_stream_resumes_without_replaying(tasks_corpus):
    def ids(start, n):
        stream = CorpusStream(tasks_corpus, "train", DRIVER_COLUMNS, 3, seed=3, start_batch=start, workers=2,
                              tasks=(1,))
        return [b["sample_id"] for _, b in zip(range(n), make_loader(stream))]

    whole = ids(0, 10)
    assert ids(4, 6) == whole[4:]
    assert len({i for b in whole[:13] for i in b}) == 30  # 10 batches of 3 of the 40 task-1 rows, none twice


@pytest.fixture(scope="module")
def labelled(corpus, tmp_path_factory):
    """The corpus with an error label on every row (error = brake > 0.5, which the last control foretells), its
    rows shuffled (a batch comes from one unit of consecutive rows: in route order they would share the label),
    one in four a validation row."""
    rows = [dict(r, error=int(r["brake"] > 0.5)) for r in train_rows(corpus)]
    rows = [rows[i] for i in np.random.default_rng(0).permutation(len(rows))]
    return write_corpus(corpus, tmp_path_factory.mktemp("labelled"), {
        "train": [r for i, r in enumerate(rows) if i % 4], "validation": rows[::4]})


def test_validation_reports_the_target_speed_heads_error_and_its_decisions_at_a_standstill(labelled, tmp_path):
    from promptdrive.trainer.driver import TARGET_SPEED_BINS

    assert main(["driver", "--data", str(labelled), "--out", str(tmp_path / "ck"), "--preset", "tiny", "--steps", "2",
                 "--quiet", "--workers", "0", "--encoder.target_speed_head", "true", "--train.checkpoint_every", "2",
                 "--train.val_rows", "0"]) == 0
    last = read_metrics(tmp_path / "ck" / "metrics.jsonl")[-1]
    assert 0.0 < last["val_target_speed_error_mps"] < max(TARGET_SPEED_BINS)
    for key in ("val_standing_go_recall", "val_standing_false_go"):  # None where no standing row is of the kind
        assert last[key] is None or 0.0 <= last[key] <= 1.0
    # Driven, its log carries the head's answer beside the plan: where a plan crawls, which of the two slowed it.
    from mcap.reader import make_reader
    from promptdrive.evaluator.pd_eval import main as pd_eval

    out = tmp_path / "drive"
    assert pd_eval(["run", "--agent", "driver", "--ckpt", str(tmp_path / "ck"), "--bench", "smoke", "--seeds", "1",
                    "--limit", "1", "--out", str(out), "--quiet", "--agent-hz", "2"]) == 0
    [log] = (out / "logs").glob("*.mcap")
    with open(log, "rb") as f:
        answers = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/agent/output"])][1:]
    assert answers and all(0.0 <= a["head_speed"] <= max(TARGET_SPEED_BINS) and 0.0 <= a["head_hold"] <= 1.0
                           for a in answers)


def test_the_uncertainty_head_trains_and_validation_reports_precision_and_recall(labelled, tmp_path, capsys):
    out = tmp_path / "ck"
    capsys.readouterr()
    assert main(["driver", "--data", str(labelled), "--out", str(out), "--steps", "80", "--batch-size", "8",
                 "--quiet", "--workers", "0", "--train.log_every", "10", "--train.checkpoint_every", "40",
                 "--train.augment_deg", "0", "--train.uncertainty_weight", "1"]) == 0
    printed = capsys.readouterr().out
    rows = read_metrics(out / "metrics.jsonl")
    bce = [r["uncertainty_bce"] for r in rows if "uncertainty_bce" in r]
    # The first logged value is the mean of steps 1-10 (an untrained head's is ln 2 = 0.69 at its first step).
    assert len(bce) == 8 and bce[0] > 0.3 and sum(bce[-2:]) / 2 < 0.7 * bce[0], bce
    first, val = [r for r in rows if "val_loss" in r]
    assert val["val_uncertainty_bce"] < first["val_uncertainty_bce"]
    validation = open_corpus(labelled).counts["validation"]
    assert val["val_uncertainty_rows"] == validation
    assert 0 <= val["val_uncertainty_precision"] <= 1 and 0 < val["val_uncertainty_recall"] <= 1
    assert f"uncertainty head at 0.5 on {validation} labelled validation rows: precision " in printed
    # The precision and recall from the counts: None where undefined.
    assert uncertainty_scores({"tp": 3, "fp": 1, "fn": 2, "labelled": 10}) == {
        "val_uncertainty_rows": 10, "val_uncertainty_precision": 0.75, "val_uncertainty_recall": 0.6}
    assert uncertainty_scores({"tp": 0, "fp": 0, "fn": 0, "labelled": 5})["val_uncertainty_precision"] is None


def test_without_error_labels_validation_has_no_precision_or_recall(corpus, tmp_path, capsys):
    rows = train_rows(corpus)
    data = write_corpus(corpus, tmp_path / "unlabelled", {"train": rows[:16], "validation": rows[16:24]})
    capsys.readouterr()
    assert main(["driver", "--data", str(data), "--out", str(tmp_path / "ck"), "--steps", "2", "--batch-size", "4",
                 "--quiet", "--workers", "0"]) == 0
    val = [r for r in read_metrics(tmp_path / "ck" / "metrics.jsonl") if "val_loss" in r][-1]
    assert val["val_uncertainty_rows"] == 0
    assert val["val_uncertainty_precision"] is None and val["val_uncertainty_recall"] is None
    assert np.isfinite(val["val_loss"]) and "no labelled validation rows" in capsys.readouterr().out
