"""Reward-guided tuning (the paper's section III-D): L = L_MLE + λ·L_rl.

For a few rows of a batch the LM, given the prompt and the target up to its waypoints, samples the action line.
Every parameter (number) in it gets a reward by Monte Carlo search: N completions from the tokens up to the end
of that number are sampled and parsed with the descriptor's codec; the reward is the negative L1 error of their
waypoints and controls against the expert's, plus a safety term (waypoints into an object, or past a red light).
The loss is PPO's clipped surrogate masked to the parameter tokens (the reward of any other token is 0), with the
greedy completion's reward as the baseline (self-critical). With one update per sample, as here, the ratio is 1
and the clip never binds: the loss is the masked policy gradient with that baseline.
"""

from __future__ import annotations

import math
import re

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


def rl_loss(model: MultiModalLM, batch: dict, aux: dict, rows: int, rollouts: int, clip: float,
            max_new_tokens: int, generator: torch.Generator, codec: NumberCodec = CODEC) -> tuple[
                torch.Tensor, dict]:
    tok = model.tokenizer
    losses, rewards, baselines = [], [], []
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
        seq = torch.tensor([ctx + prefix + sampled], device=joint.device)
        logits = model.logits(seq, aux["joint"][i:i + 1])[0, len(ctx) + len(prefix) - 1:-1]
        tokens = seq[0, len(ctx) + len(prefix):]
        mask = torch.tensor([k is not None for k in owner], device=joint.device)
        adv = torch.tensor([number_reward[k] - base if k is not None else 0.0 for k in owner], device=joint.device)
        with torch.no_grad():
            old = F.log_softmax(logits.float(), -1).gather(1, tokens[:, None])[:, 0]
        losses.append(clipped_pg_loss(logits, tokens, old, adv, mask, clip))
        rewards.append(sum(number_reward.values()) / len(number_reward))
        baselines.append(base)
    if not losses:
        return aux["joint"].sum() * 0, {"rl_reward": float("nan"), "rl_baseline": float("nan")}
    return torch.stack(losses).mean(), {"rl_reward": sum(rewards) / len(rewards),
                                        "rl_baseline": sum(baselines) / len(baselines)}
