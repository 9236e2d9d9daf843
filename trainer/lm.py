"""The LM with multi-modal prefix tokens: the joint tokens, projected to the LM's width, stand where the prompt's
`<mm_tokens>` placeholder is; the LM learns the target text by maximum likelihood.

Two decoders share one code path (both take input embeddings and return logits): `TinyCausalLM`, a small causal
transformer with a BPE vocabulary trained on the corpus, and any local Hugging Face causal LM (`--lm PATH`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path

import torch
import torch.nn.functional as F
from promptdrive.descriptor.lint import SPECIAL_TOKENS, train_bpe
from promptdrive.descriptor.render import MM_TOKENS
from torch import nn

from .encoder import JointTokenEncoder
from .presets import EncoderConfig, LMConfig

PAD, BOS, EOS = SPECIAL_TOKENS[:3]
IGNORE = -100


class TextTokenizer:
    """One interface over a `tokenizers.Tokenizer` trained here and a Hugging Face fast tokenizer: ids with
    character offsets, decoding, and the ids of the special tokens the LM needs."""

    def __init__(self, tokenizer, hf: bool = False):
        self.tok, self.hf = tokenizer, hf
        if hf:
            if tokenizer.pad_token is None:
                tokenizer.add_special_tokens({"pad_token": tokenizer.eos_token or PAD})
            if MM_TOKENS not in tokenizer.get_vocab():
                tokenizer.add_special_tokens({"additional_special_tokens": [MM_TOKENS]})
            vocab = tokenizer.get_vocab()
            self.mm_id, self.pad_id = vocab[MM_TOKENS], tokenizer.pad_token_id
            self.eos_id = tokenizer.eos_token_id if tokenizer.eos_token_id is not None else self.pad_id
        else:
            self.mm_id, self.pad_id, self.eos_id = (tokenizer.token_to_id(t) for t in (MM_TOKENS, PAD, EOS))

    def __len__(self) -> int:
        return len(self.tok) if self.hf else self.tok.get_vocab_size()

    def encode(self, text: str) -> tuple[list[int], list[tuple[int, int]]]:
        if self.hf:
            enc = self.tok(text, add_special_tokens=False, return_offsets_mapping=True)
            return enc["input_ids"], [tuple(o) for o in enc["offset_mapping"]]
        enc = self.tok.encode(text, add_special_tokens=False)
        return enc.ids, enc.offsets

    def decode(self, ids: list[int]) -> str:
        ids = [i for i in ids if i not in (self.pad_id, self.eos_id)]
        return self.tok.decode(ids, skip_special_tokens=True) if self.hf else self.tok.decode(ids)

    def save(self, path: Path) -> None:
        if self.hf:
            raise ValueError("a Hugging Face tokenizer stays with its model folder")
        self.tok.save(str(path))

    @classmethod
    def load(cls, path: Path) -> TextTokenizer:
        from tokenizers import Tokenizer

        return cls(Tokenizer.from_file(str(path)))


def train_tokenizer(texts: Iterable[str], vocab_size: int) -> TextTokenizer:
    """The descriptor lint's byte-level BPE (digits one per token, reversible), trained on the corpus text."""
    return TextTokenizer(train_bpe(texts, vocab_size))


class TinyCausalLM(nn.Module):
    """A small GPT: token and learned position embeddings, pre-norm causal transformer, tied output layer."""

    def __init__(self, cfg: LMConfig, vocab_size: int):
        super().__init__()
        self.cfg = cfg
        self.tokens = nn.Embedding(vocab_size, cfg.width)
        self.position = nn.Embedding(cfg.max_len, cfg.width)
        layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, 4 * cfg.width, 0.0, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.width)
        nn.init.normal_(self.tokens.weight, std=0.02)
        nn.init.normal_(self.position.weight, std=0.02)

    @property
    def width(self) -> int:
        return self.cfg.width

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self.tokens(ids)

    def forward(self, embeds: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        n = embeds.shape[1]
        if n > self.cfg.max_len:
            raise ValueError(f"sequence of {n} tokens is longer than lm.max_len {self.cfg.max_len}")
        h = embeds + self.position(torch.arange(n, device=embeds.device))
        causal = nn.Transformer.generate_square_subsequent_mask(n, device=embeds.device)
        # Padding is only ever on the right, after every real token: the causal mask alone keeps it out.
        h = self.blocks(h, mask=causal, is_causal=True)
        return self.norm(h) @ self.tokens.weight.T


class HFCausalLM(nn.Module):
    """A local Hugging Face causal LM behind the same interface (embeddings in, logits out)."""

    def __init__(self, path: str | Path, tokenizer: TextTokenizer):
        super().__init__()
        try:
            from transformers import AutoModelForCausalLM
        except ImportError:
            raise ImportError("--lm needs transformers: pip install 'promptdrive[hf]'") from None
        self.model = AutoModelForCausalLM.from_pretrained(str(path))
        if self.model.get_input_embeddings().num_embeddings < len(tokenizer):
            self.model.resize_token_embeddings(len(tokenizer))

    @property
    def width(self) -> int:
        return self.model.get_input_embeddings().embedding_dim

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self.model.get_input_embeddings()(ids)

    def forward(self, embeds: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        return self.model(inputs_embeds=embeds, attention_mask=attention_mask).logits


def load_hf_tokenizer(path: str | Path) -> TextTokenizer:
    try:
        from transformers import AutoTokenizer
    except ImportError:
        raise ImportError("--lm needs transformers: pip install 'promptdrive[hf]'") from None
    return TextTokenizer(AutoTokenizer.from_pretrained(str(path), use_fast=True), hf=True)


class MultiModalLM(nn.Module):
    """Joint token encoder + projection + causal LM. Sequences are [system + prompt (the placeholder expanded to
    the encoder's N joint tokens)] + target + EOS, right-padded; the loss is on the target and EOS only."""

    def __init__(self, encoder_cfg: EncoderConfig, lm: nn.Module, tokenizer: TextTokenizer):
        super().__init__()
        self.encoder = JointTokenEncoder(encoder_cfg)
        self.lm, self.tokenizer = lm, tokenizer
        self.project = nn.Sequential(nn.Linear(encoder_cfg.token_dim, lm.width), nn.GELU(), nn.Linear(lm.width, lm.width))

    @property
    def banned(self) -> list[int]:
        """Tokens the LM may never write."""
        return sorted({self.tokenizer.mm_id, self.tokenizer.pad_id} - {self.tokenizer.eos_id})

    @property
    def num_prefix_tokens(self) -> int:
        return self.encoder.num_tokens

    def context_ids(self, system: str, prompt: str) -> list[int]:
        ids, _ = self.tokenizer.encode(f"{system}\n{prompt}\n")
        if ids.count(self.tokenizer.mm_id) != 1:
            raise ValueError(f"a prompt must hold {MM_TOKENS} exactly once; this one holds it "
                             f"{ids.count(self.tokenizer.mm_id)} times: {prompt[:80]!r}")
        k = ids.index(self.tokenizer.mm_id)
        return ids[:k] + [self.tokenizer.mm_id] * self.num_prefix_tokens + ids[k + 1:]

    def sequences(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        """Token ids (B, L) right-padded, labels (IGNORE outside the target), and where each target starts."""
        rows, labels, starts = [], [], []
        for system, prompt, target in zip(batch["system"], batch["prompt"], batch["target"]):
            ctx = self.context_ids(system, prompt)
            tgt, _ = self.tokenizer.encode(target)
            rows.append(ctx + tgt + [self.tokenizer.eos_id])
            labels.append([IGNORE] * len(ctx) + tgt + [self.tokenizer.eos_id])
            starts.append(len(ctx))
        n = max(map(len, rows))
        ids = torch.full((len(rows), n), self.tokenizer.pad_id, dtype=torch.long)
        lab = torch.full((len(rows), n), IGNORE, dtype=torch.long)
        for i, (r, la) in enumerate(zip(rows, labels)):
            ids[i, :len(r)], lab[i, :len(la)] = torch.tensor(r), torch.tensor(la)
        return ids, lab, starts

    def logits(self, ids: torch.Tensor, joint: torch.Tensor) -> torch.Tensor:
        """Logits of every position of `ids`, the placeholder slots filled, in order, with the joint tokens."""
        embeds = self.lm.embed(ids.clamp(min=0))
        slots = ids == self.tokenizer.mm_id
        embeds = embeds.masked_scatter(slots[..., None], self.project(joint).to(embeds.dtype))
        mask = (ids != self.tokenizer.pad_id) | slots
        return self.lm(embeds, mask.long())

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """MLE loss on the targets; returns it and what the RL loss needs."""
        ids, labels, starts = self.sequences(batch)
        ids, labels = ids.to(self._device()), labels.to(self._device())
        joint = self.encoder(batch)
        logits = self.logits(ids, joint)
        loss = F.cross_entropy(logits[:, :-1].flatten(0, 1).float(), labels[:, 1:].flatten(), ignore_index=IGNORE)
        return loss, {"joint": joint, "ids": ids, "starts": starts}

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    @torch.no_grad()
    def generate(self, ids: list[list[int]], joint: torch.Tensor, max_new_tokens: int, sample: bool = False,
                 generator: torch.Generator | None = None) -> list[list[int]]:
        """Continues each row of `ids` (context, maybe a partial target) until EOS or `max_new_tokens`; returns the
        new tokens of each row. Greedy unless `sample`. Rows may differ in length (right padding, causal)."""
        b = len(ids)
        lengths = torch.tensor([len(r) for r in ids])
        buf = torch.full((b, int(lengths.max()) + max_new_tokens), self.tokenizer.pad_id, dtype=torch.long)
        for i, r in enumerate(ids):
            buf[i, :len(r)] = torch.tensor(r)
        buf = buf.to(self._device())
        done = torch.zeros(b, dtype=torch.bool)
        new: list[list[int]] = [[] for _ in range(b)]
        rows = torch.arange(b)
        for _ in range(max_new_tokens):
            width = int(lengths.max())
            logits = self.logits(buf[:, :width], joint)[rows, lengths - 1].float()
            logits[:, self.banned] = -math.inf  # a generated placeholder or padding would shift the prefix
            # Sampled on the CPU, where the (CPU) generator lives, whatever the model's device.
            nxt = (torch.multinomial(F.softmax(logits, -1).cpu(), 1, generator=generator)[:, 0] if sample
                   else logits.argmax(-1).cpu())
            for i in range(b):
                if done[i]:
                    continue
                tok = int(nxt[i])
                if tok == self.tokenizer.eos_id:
                    done[i] = True
                    continue
                new[i].append(tok)
                buf[i, lengths[i]] = tok
                lengths[i] += 1
            if done.all():
                break
        return new


def tokenizer_texts(batches: Iterable[dict]) -> Iterable[str]:
    for b in batches:
        yield from (f"{s}\n{p}\n{t}" for s, p, t in zip(b["system"], b["prompt"], b["target"]))


def lm_summary(model: MultiModalLM) -> str:
    n = sum(p.numel() for p in model.parameters())
    return json.dumps({"parameters": n, "prefix_tokens": model.num_prefix_tokens})
