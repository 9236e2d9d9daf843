"""Reward-guided tuning (the paper's section III-D): L = L_MLE + λ·L_rl.

For a few rows of a batch the LM, given the prompt and the target up to its waypoints, samples the action line.
Every parameter (number) in it gets a reward by Monte Carlo search: N completions from the tokens up to the end
of that number are sampled and parsed with the descriptor's codec; the reward is the negative L1 error of their
waypoints and controls against the expert's, plus a safety term (waypoints into an object, or past a red light).
The loss is PPO's clipped surrogate masked to the parameter tokens (the reward of any other token is 0), with the
greedy completion's reward as the baseline (self-critical). The sampled batch is used for several update passes
(`train.rl_epochs`): the first, with the MLE loss, has the ratio 1 (the masked policy gradient with that
baseline); the later ones compare the updated policy with the sampling one, so the clip binds where it moved
further than `train.rl_clip`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from promptdrive.descriptor.codec import NumberCodec

from .lm import MultiModalLM

PARSE_PENALTY = 10.0  # reward of a completion whose waypoints cannot be read back [m of L1]
SAFETY_PENALTY = 5.0
CODEC = NumberCodec()
SAFETY_RADIUS = 1.5  # [m] a waypoint this close to an object's centre
_WAYPOINTS = re.compile(r"waypoints?\s*[:=]?\s*", re.IGNORECASE)


def reward(text: str, truth: torch.Tensor, controls: torch.Tensor, facts: dict | None, codec: NumberCodec) -> float:
    """−(L1 of the parsed waypoints against `truth` (4×2) + L1 of steer, throttle, brake against the expert's), minus
    the safety penalty. A control the text does not give counts as an error of 1."""
    parsed = codec.parse(text)
    if not parsed.waypoints or len(parsed.waypoints) != len(truth):
        return -PARSE_PENALTY
    pred = torch.tensor(parsed.waypoints, dtype=torch.float32)
    said = [parsed.steer, parsed.throttle, parsed.brake]
    control_error = sum(1.0 if v is None else abs(v - float(c)) for v, c in zip(said, controls)) / 3
    r = -float((pred - truth).abs().mean()) - control_error
    if facts is not None and not is_safe(pred, facts):
        r -= SAFETY_PENALTY
    return r


def is_safe(waypoints: torch.Tensor, facts: dict) -> bool:
    for o in facts.get("objects") or []:
        if float(torch.hypot(waypoints[:, 0] - o["x"], waypoints[:, 1] - o["y"]).min()) < SAFETY_RADIUS:
            return False
    light, dist = facts.get("traffic_light"), facts.get("traffic_light_distance")
    runs_the_red = light == "red" and dist is not None and not math.isnan(dist) and float(waypoints[-1, 0]) > dist
    return not runs_the_red


def clipped_pg_loss(logits: torch.Tensor, tokens: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor,
                    mask: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's clipped surrogate on the masked (parameter) tokens: logits (T, V) predicting `tokens` (T,)."""
    logp = F.log_softmax(logits.float(), -1).gather(1, tokens[:, None])[:, 0]
    ratio = torch.exp(logp - old_logp)
    surrogate = torch.minimum(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages)
    m = mask.float()
    return -(surrogate * m).sum() / m.sum().clamp(min=1)


def token_spans(tokenizer, ids: list[int]) -> list[tuple[int, int]]:
    """Character span of each token of `ids` in decode(ids) (by incremental decoding)."""
    spans, prev = [], 0
    for k in range(1, len(ids) + 1):
        n = len(tokenizer.decode(ids[:k]))
        spans.append((prev, n))
        prev = n
    return spans


@dataclass
class Rollout:
    """One row's sampled action, its parameter tokens and their advantages: what every update pass reuses."""

    row: int  # the row of the batch it was sampled for
    ids: list[int]  # context + target prefix + sampled tokens
    start: int  # where the sampled tokens begin in ids
    mask: torch.Tensor  # (sampled,) True on the tokens of a number
    advantages: torch.Tensor  # (sampled,) the number's Monte Carlo reward minus the greedy baseline, 0 elsewhere
    reward: float
    baseline: float
    old_logp: torch.Tensor | None = None  # log-probabilities of the sampled tokens under the sampling policy


def sample_rollouts(model: MultiModalLM, batch: dict, aux: dict, rows: int, rollouts: int, max_new_tokens: int,
                    generator: torch.Generator, codec: NumberCodec = CODEC) -> list[Rollout]:
    """Samples the action of the first `rows` rows of the batch and scores each of its numbers by `rollouts`
    Monte Carlo completions (no gradients)."""
    tok = model.tokenizer
    out = []
    for i in range(min(rows, len(batch["target"]))):
        target = batch["target"][i]
        m = _WAYPOINTS.search(target)
        if m is None:
            continue
        if float(batch["waypoints_valid"][i]) == 0:
            continue  # the log ended before these waypoints: nothing to score against
        truth = batch["waypoints"][i].detach().cpu().float()
        controls = batch["controls"][i].detach().cpu().float()
        facts = batch["facts"][i] if "facts" in batch else None
        ctx = model.context_ids(batch["system"][i], batch["prompt"][i])
        tgt, offsets = tok.encode(target)
        prefix = [t for t, (_, e) in zip(tgt, offsets) if e <= m.end()]
        joint = aux["joint"][i:i + 1].detach()
        sampled = model.generate([ctx + prefix], joint, max_new_tokens, sample=True, generator=generator)[0]
        if not sampled:
            continue
        spans = token_spans(tok, prefix + sampled)[len(prefix):]
        text = tok.decode(prefix + sampled)
        numbers = [(a, b) for a, b in codec.parameter_spans(text) if a >= len(tok.decode(prefix))]
        # The last token of each number, and which tokens belong to it.
        owner = [next((k for k, (a, b) in enumerate(numbers) if s < b and e > a), None) for s, e in spans]
        last = {k: j for j, k in enumerate(owner) if k is not None}
        if not last:
            continue
        starts = [ctx + prefix + sampled[:j + 1] for k, j in sorted(last.items()) for _ in range(rollouts)]
        completions = model.generate(starts, joint.expand(len(starts), -1, -1), max_new_tokens, sample=True,
                                     generator=generator)
        number_reward = {}
        for n, (k, j) in enumerate(sorted(last.items())):
            outs = completions[n * rollouts:(n + 1) * rollouts]
            number_reward[k] = sum(reward(tok.decode(prefix + sampled[:j + 1] + c), truth, controls, facts,
                                          codec)
                                   for c in outs) / rollouts
        greedy = model.generate([ctx + prefix], joint, max_new_tokens)[0]
        base = reward(tok.decode(prefix + greedy), truth, controls, facts, codec)
        mask = torch.tensor([k is not None for k in owner], device=joint.device)
        adv = torch.tensor([number_reward[k] - base if k is not None else 0.0 for k in owner], device=joint.device)
        out.append(Rollout(i, ctx + prefix + sampled, len(ctx) + len(prefix), mask, adv,
                           sum(number_reward.values()) / len(number_reward), base))
    return out


def null_rollout(model: MultiModalLM, batch: dict) -> Rollout:
    """A rollout of row 0 with no parameter token: its loss is 0, but computing it runs the model, as the ranks of
    a distributed run must all do when one of them has nothing to score."""
    ctx = model.context_ids(batch["system"][0], batch["prompt"][0])
    zero = torch.zeros(1, device=batch["speed"].device)
    return Rollout(0, ctx + [model.tokenizer.eos_id], len(ctx), zero.bool(), zero, math.nan, math.nan, zero)


def rollout_loss(model: MultiModalLM, samples: list[Rollout], joint: torch.Tensor, where: list[int],
                 clip: float) -> tuple[torch.Tensor, dict]:
    """The mean clipped surrogate of the rollouts, rollout k read with joint tokens `joint[where[k]]`. The first
    pass records each rollout's sampling log-probabilities (its ratio is then 1). Returns it with the mean reward,
    baseline and the share of parameter tokens where the clip binds (`rl_clip_fraction`: the clipped term is the
    smaller one and the ratio is outside [1 - clip, 1 + clip], so those tokens get no gradient)."""
    losses, bound, counted = [], 0, 0
    for k, r in enumerate(samples):
        seq = torch.tensor([r.ids], device=joint.device)
        logits = model.logits(seq, joint[where[k]:where[k] + 1])[0, r.start - 1:-1]
        tokens = seq[0, r.start:]
        if r.old_logp is None:
            with torch.no_grad():
                r.old_logp = F.log_softmax(logits.float(), -1).gather(1, tokens[:, None])[:, 0]
        losses.append(clipped_pg_loss(logits, tokens, r.old_logp, r.advantages, r.mask, clip))
        with torch.no_grad():
            ratio = torch.exp(F.log_softmax(logits.float(), -1).gather(1, tokens[:, None])[:, 0] - r.old_logp)
            bound += int((clip_binds(ratio, r.advantages, clip) & r.mask).sum())
            counted += int(r.mask.sum())
    scored = [r for r in samples if not math.isnan(r.reward)]
    if not losses:
        return joint.sum() * 0, {"rl_reward": math.nan, "rl_baseline": math.nan, "rl_clip_fraction": math.nan}
    return torch.stack(losses).mean(), {
        "rl_reward": sum(r.reward for r in scored) / len(scored) if scored else math.nan,
        "rl_baseline": sum(r.baseline for r in scored) / len(scored) if scored else math.nan,
        "rl_clip_fraction": bound / counted if counted else math.nan}


def clip_binds(ratio: torch.Tensor, advantages: torch.Tensor, clip: float) -> torch.Tensor:
    """Where PPO's minimum takes the clipped term at a clipped ratio: there the token's gradient is zero."""
    return ((advantages > 0) & (ratio > 1 + clip)) | ((advantages < 0) & (ratio < 1 - clip))


def rl_loss(model: MultiModalLM, batch: dict, aux: dict, rows: int, rollouts: int, clip: float,
            max_new_tokens: int, generator: torch.Generator, codec: NumberCodec = CODEC) -> tuple[
                torch.Tensor, dict]:
    """One update pass's reward-guided loss on freshly sampled actions (sample_rollouts, then rollout_loss)."""
    samples = sample_rollouts(model, batch, aux, rows, rollouts, max_new_tokens, generator, codec)
    loss, stats = rollout_loss(model, samples, aux["joint"], [r.row for r in samples], clip)
    return loss, {"rl_reward": stats["rl_reward"], "rl_baseline": stats["rl_baseline"]}
