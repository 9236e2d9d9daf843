"""The template lint: render every template against real frames and fail on what would spoil a corpus.

Checks: unrendered placeholders, empty output, a prompt without its multi-modal token placeholder, a number the
codec cannot read back (waypoints, controls, speed, target point must parse to the frame's values), and prompts or
targets over a token budget, counted with a real BPE tokenizer trained on the rendered text (digits kept apart,
as the LM's will be). Frames come from the sample logs shipped in `prompts/samples/` unless others are given.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from promptdrive.collector.logformat import Frame
from promptdrive.collector.reader import RouteLog

from .codec import NumberCodec
from .facts import facts_of
from .render import DEFAULT_DIR, MM_TOKENS, Renderer

SAMPLE_LOGS = sorted((DEFAULT_DIR / "samples").glob("*.mcap"))
PLACEHOLDERS = ("{{", "}}", "{%", "%}", "{#", "#}")
MAX_PROMPT_TOKENS = 160  # [tokens] without the multi-modal tokens
MAX_TARGET_TOKENS = 256
VOCAB_SIZE = 2000
SPECIAL_TOKENS = ("<pad>", "<bos>", "<eos>", MM_TOKENS)


@dataclass
class LintReport:
    samples: int = 0
    problems: list[str] = field(default_factory=list)
    prompt_tokens: list[int] = field(default_factory=list)
    target_tokens: list[int] = field(default_factory=list)
    variants_seen: dict[str, set] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        p, t = np.array(self.prompt_tokens or [0]), np.array(self.target_tokens or [0])
        seen = ", ".join(f"{k} {sorted(v)}" for k, v in sorted(self.variants_seen.items()))
        lines = [f"{self.samples} samples rendered; phrasings used: {seen}",
                 f"prompt tokens: mean {p.mean():.0f}, max {p.max()} (budget {MAX_PROMPT_TOKENS}); "
                 f"target tokens: mean {t.mean():.0f}, max {t.max()} (budget {MAX_TARGET_TOKENS})"]
        lines += [f"problem: {m}" for m in self.problems[:20]]
        if len(self.problems) > 20:
            lines.append(f"... and {len(self.problems) - 20} more problems")
        lines.append("lint: ok" if self.ok else f"lint: {len(self.problems)} problems")
        return "\n".join(lines)


def train_bpe(texts: Iterable[str], vocab_size: int = VOCAB_SIZE):
    """A byte-level BPE (Hugging Face `tokenizers`) trained on `texts`: reversible (decode(encode(t)) == t, so a
    model's output decodes to text the codec parses as written), digits one per token. The same tokenizer the
    trainer's small LM uses, so the lint's token counts are what it sees."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Digits(individual_digits=True),
                                                 pre_tokenizers.ByteLevel(add_prefix_space=False)])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(texts, trainer)
    return tok


def lint(frames: Iterable[Frame], renderer: Renderer) -> LintReport:
    codec: NumberCodec = renderer.codec
    report = LintReport(variants_seen={n: set() for n in renderer.templates})
    rendered = []
    for frame in frames:
        facts = facts_of(frame)
        text = renderer.render(facts)
        report.samples += 1
        where = f"{facts.sample_id}"
        for name in ("system", "prompt", "target"):
            out = getattr(text, name)
            report.variants_seen[name].add(text.variants[name])
            if not out.strip():
                report.problems.append(f"{where} {name}@{text.variants[name]}: empty")
            for mark in PLACEHOLDERS:
                if mark in out:
                    report.problems.append(f"{where} {name}@{text.variants[name]}: unrendered '{mark}'")
        if MM_TOKENS not in text.prompt:
            report.problems.append(f"{where} prompt@{text.variants['prompt']}: no {MM_TOKENS} placeholder")
        got = codec.parse(text.target)
        for problem in got.problems:
            report.problems.append(f"{where} target@{text.variants['target']}: {problem}")
        if got.missing:
            report.problems.append(f"{where} target@{text.variants['target']}: cannot read back {got.missing}")
        elif got.waypoints != [tuple(codec.rounded("waypoint", v) for v in p) for p in facts.waypoints] or (
                got.steer, got.throttle, got.brake) != tuple(
                codec.rounded("control", v) for v in (facts.steer, facts.throttle, facts.brake)):
            report.problems.append(f"{where} target@{text.variants['target']}: numbers read back differ")
        status = codec.parse(text.prompt)
        if status.speed != codec.rounded("speed", facts.speed) or status.target_point != (
                codec.rounded("waypoint", facts.target_x), codec.rounded("waypoint", facts.target_y)):
            report.problems.append(f"{where} prompt@{text.variants['prompt']}: speed or target point not readable")
        rendered.append(text)
    if rendered:
        tok = train_bpe([t.system + "\n" + t.prompt + "\n" + t.target for t in rendered])
        for text in rendered:
            p = len(tok.encode(text.prompt.replace(MM_TOKENS, "")).ids)
            t = len(tok.encode(text.target).ids)
            report.prompt_tokens.append(p)
            report.target_tokens.append(t)
            if p > MAX_PROMPT_TOKENS:
                report.problems.append(f"prompt of {p} tokens is over the budget of {MAX_PROMPT_TOKENS}")
            if t > MAX_TARGET_TOKENS:
                report.problems.append(f"target of {t} tokens is over the budget of {MAX_TARGET_TOKENS}")
    return report


def frames_of(paths: Iterable[Path]) -> Iterable[Frame]:
    for path in paths:
        yield from RouteLog(path).frames()
